//! The process's resident memory, for the report's figures of one step (Linux; elsewhere none).

/// A `VmRSS`/`VmHWM` line of /proc/self/status, in bytes.
fn status_bytes(key: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kib: u64 = line[key.len()..]
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib * 1024)
}

/// Resident memory now.
pub fn current() -> Option<u64> {
    status_bytes("VmRSS:")
}

/// Starts a new peak: the kernel's high-water mark is set back to the current resident size
/// (`echo 5 > /proc/self/clear_refs`), so `peak` after a step is that step's peak.
pub fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// The highest resident memory since the last `reset_peak` (or since the start).
pub fn peak() -> Option<u64> {
    status_bytes("VmHWM:")
}
