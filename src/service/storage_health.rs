//! The data folder's health: the folder and database opened at start must still be the ones on disk, and writes must work.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// What `problem()` reports, most serious first.
#[derive(Debug, Default)]
struct Faults {
    /// Sticky: the folder or database was deleted or replaced; only a restart helps, since
    /// everything written from now on would go to files no restart can find.
    replaced: Option<String>,
    /// Clears itself: the last write failed (disk full, read-only or immutable folder).
    write: Option<String>,
}

pub struct StorageHealth {
    /// (path, (device, inode)) as opened at start.
    identity: Vec<(PathBuf, (u64, u64))>,
    faults: Mutex<Faults>,
}

fn file_id(path: &Path) -> std::io::Result<(u64, u64)> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        let m = std::fs::metadata(path)?;
        Ok((m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        std::fs::metadata(path).map(|_| (0, 0))
    }
}

impl StorageHealth {
    /// Remember the identity of `paths` (the data folder and the database file) now.
    pub fn new(paths: &[PathBuf]) -> std::io::Result<StorageHealth> {
        let mut identity = Vec::new();
        for p in paths {
            identity.push((p.clone(), file_id(p)?));
        }
        Ok(StorageHealth {
            identity,
            faults: Mutex::new(Faults::default()),
        })
    }

    fn faults(&self) -> std::sync::MutexGuard<'_, Faults> {
        self.faults.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Compare the folder and database with the ones opened at start (two `stat`s). A mismatch
    /// is remembered until restart.
    pub fn check_identity(&self) {
        if self.faults().replaced.is_some() {
            return;
        }
        for (path, id) in &self.identity {
            let now = file_id(path);
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            let why = match now {
                Ok(now) if now == *id => continue,
                Ok(_) => {
                    format!("the data folder's `{name}` was replaced since the server started")
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    format!("the data folder's `{name}` was deleted since the server started")
                }
                Err(e) => format!(
                    "the data folder's `{name}` cannot be checked ({})",
                    e.kind()
                ),
            };
            tracing::error!("{why}; new jobs are refused until the server is restarted on a working data folder");
            self.faults().replaced = Some(format!(
                "{why}; jobs would not survive a restart, so new ones are refused; restart the server"
            ));
            return;
        }
    }

    /// A write to the job database failed; `why` is shown in `/ready`.
    pub fn write_failed(&self, why: String) {
        let mut f = self.faults();
        if f.write.is_none() {
            tracing::error!("storage fault: {why}");
        }
        f.write = Some(why);
    }

    /// A write succeeded again.
    pub fn write_worked(&self) {
        let mut f = self.faults();
        if f.write.take().is_some() {
            tracing::info!("storage works again");
        }
    }

    /// Whether the folder was replaced (new jobs must be refused).
    pub fn replaced(&self) -> Option<String> {
        self.faults().replaced.clone()
    }

    /// Why storage does not work right now, if it does not.
    pub fn problem(&self) -> Option<String> {
        let f = self.faults();
        f.replaced.clone().or_else(|| f.write.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replaced_folder_is_noticed_and_stays_noticed() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        std::fs::create_dir_all(&data).unwrap();
        let h = StorageHealth::new(std::slice::from_ref(&data)).unwrap();
        h.check_identity();
        assert_eq!(h.problem(), None);
        std::fs::rename(&data, dir.path().join("old")).unwrap();
        std::fs::create_dir_all(&data).unwrap();
        h.check_identity();
        assert!(
            h.replaced().unwrap().contains("replaced"),
            "{:?}",
            h.problem()
        );
        std::fs::remove_dir_all(&data).unwrap();
        std::fs::rename(dir.path().join("old"), &data).unwrap();
        h.check_identity();
        assert!(h.replaced().is_some());
    }

    #[test]
    fn write_faults_clear_themselves() {
        let dir = tempfile::tempdir().unwrap();
        let h = StorageHealth::new(&[dir.path().to_path_buf()]).unwrap();
        h.write_failed("disk full".into());
        assert_eq!(h.problem().as_deref(), Some("disk full"));
        assert_eq!(h.replaced(), None);
        h.write_worked();
        assert_eq!(h.problem(), None);
    }
}
