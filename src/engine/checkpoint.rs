//! Checkpoints of a running job: a JSON header and named raw f32 arrays, written atomically;
//! what a stage keeps in one, and how a resumed job reads it back.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use anyhow::{bail, Context};

use super::adam::Adam;
use super::variables::Variables;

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

/// Where a stage's optimisation stands: what a checkpoint keeps of it.
pub struct StageState {
    pub vars: Variables,
    pub adam: Adam,
    /// The best iterate so far and its loss.
    pub best: Vec<f32>,
    pub best_loss: f32,
    /// The loss terms of the stage's first iteration.
    pub first: BTreeMap<String, f32>,
}

impl StageState {
    /// Write the state of stage `stage` at `iteration`, with the summaries of the stages before.
    pub fn save(
        &self,
        path: &Path,
        stage: u64,
        iteration: u32,
        summaries: &serde_json::Map<String, serde_json::Value>,
    ) -> anyhow::Result<()> {
        let mut arrays = BTreeMap::new();
        arrays.insert("vars".to_string(), self.vars.data.clone());
        arrays.insert("m".to_string(), self.adam.m.clone());
        arrays.insert("v".to_string(), self.adam.v.clone());
        arrays.insert("best".to_string(), self.best.clone());
        let best_loss = self.best_loss;
        let meta = serde_json::json!({
            "stage": stage, "iteration": iteration, "adam_step": self.adam.step,
            "best_loss": if best_loss.is_finite() { Some(best_loss) } else { None },
            "first_losses": self.first, "summaries": summaries,
        });
        Checkpoint { meta, arrays }.save(path)
    }
}

/// A job's checkpoint as read back: the stage in progress and where it stood, and the
/// summaries of the stages before it.
pub struct Resume {
    pub stage: u64,
    iteration: u32,
    vars: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    adam_step: u32,
    best: Vec<f32>,
    best_loss: f32,
    first_losses: BTreeMap<String, f32>,
    pub summaries: serde_json::Value,
}

impl Resume {
    /// The checkpoint's maps (or latent), in the variables' order.
    pub fn vars(&self) -> &[f32] {
        &self.vars
    }

    pub fn load(path: &Path) -> anyhow::Result<Resume> {
        let mut c = Checkpoint::load(path)?;
        let m = &c.meta;
        let get = |k: &str| {
            m.get(k)
                .with_context(|| format!("checkpoint meta lacks {k}"))
        };
        Ok(Resume {
            stage: get("stage")?.as_u64().context("stage")?,
            iteration: get("iteration")?.as_u64().context("iteration")? as u32,
            adam_step: get("adam_step")?.as_u64().context("adam_step")? as u32,
            best_loss: m
                .get("best_loss")
                .and_then(|v| v.as_f64())
                .map_or(f32::INFINITY, |v| v as f32),
            first_losses: serde_json::from_value(get("first_losses")?.clone())?,
            summaries: m
                .get("summaries")
                .cloned()
                .unwrap_or(serde_json::Value::Null),
            vars: c.arrays.remove("vars").context("vars")?,
            m: c.arrays.remove("m").context("m")?,
            v: c.arrays.remove("v").context("v")?,
            best: c.arrays.remove("best").context("best")?,
        })
    }

    /// Put the checkpoint's state into `state`, made afresh for the same stage; returns the
    /// iteration to continue at.
    pub fn restore(self, state: &mut StageState) -> anyhow::Result<u32> {
        anyhow::ensure!(
            self.vars.len() == state.vars.data.len(),
            "checkpoint does not fit this stage"
        );
        anyhow::ensure!(
            self.v.len() == state.adam.v.len(),
            "checkpoint's optimiser state does not fit this stage"
        );
        state.vars.data = self.vars;
        state.adam.m = self.m;
        state.adam.v = self.v;
        state.adam.step = self.adam_step;
        state.best = self.best;
        state.best_loss = self.best_loss;
        state.first = self.first_losses;
        Ok(self.iteration)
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
