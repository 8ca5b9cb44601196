//! Checkpoints of a running job: a JSON header and named raw f32 arrays, written atomically.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use anyhow::{bail, Context};

const MAGIC: &[u8; 8] = b"MTCKPT1\n";

#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub meta: serde_json::Value,
    pub arrays: BTreeMap<String, Vec<f32>>,
}

impl Checkpoint {
    /// Write to `path` through a temporary file and a rename, so a kill at any moment leaves
    /// either the old or the new checkpoint, never a torn one.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let lens: BTreeMap<&String, usize> =
            self.arrays.iter().map(|(k, v)| (k, v.len())).collect();
        let header = serde_json::to_vec(&serde_json::json!({"meta": self.meta, "arrays": lens}))?;
        let tmp = path.with_extension("tmp");
        {
            let mut f = std::io::BufWriter::new(
                std::fs::File::create(&tmp)
                    .with_context(|| format!("creating {}", tmp.display()))?,
            );
            f.write_all(MAGIC)?;
            f.write_all(&(header.len() as u64).to_le_bytes())?;
            f.write_all(&header)?;
            for v in self.arrays.values() {
                for x in v {
                    f.write_all(&x.to_le_bytes())?;
                }
            }
            f.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        }
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
        Ok(())
    }

    pub fn load(path: &Path) -> anyhow::Result<Checkpoint> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        if bytes.len() < 16 || &bytes[..8] != MAGIC {
            bail!("{} is not a checkpoint", path.display());
        }
        let hlen = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(
            bytes
                .get(16..16 + hlen)
                .context("truncated checkpoint header")?,
        )?;
        let lens: BTreeMap<String, usize> = serde_json::from_value(header["arrays"].clone())?;
        let mut pos = 16 + hlen;
        let mut arrays = BTreeMap::new();
        for (name, n) in lens {
            let raw = bytes
                .get(pos..pos + 4 * n)
                .with_context(|| format!("checkpoint array {name} truncated"))?;
            arrays.insert(
                name,
                raw.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            );
            pos += 4 * n;
        }
        Ok(Checkpoint {
            meta: header["meta"].clone(),
            arrays,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.bin");
        let mut arrays = BTreeMap::new();
        arrays.insert("a".to_string(), vec![1.0, -2.5, f32::MAX]);
        arrays.insert("b".to_string(), vec![]);
        let c = Checkpoint {
            meta: serde_json::json!({"stage": "transfer", "iteration": 7}),
            arrays,
        };
        c.save(&p).unwrap();
        assert_eq!(Checkpoint::load(&p).unwrap(), c);
        std::fs::write(&p, b"MTCKPT1\n\xff\xff").unwrap();
        assert!(Checkpoint::load(&p).is_err());
    }
}
