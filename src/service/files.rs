//! Where a job's files (inputs, checkpoint, outputs) live: the data folder itself (the embedded
//! default), or an object store that replicas share (`object_store`: a shared folder, S3, GCS
//! or Azure by URL), staged through a local cache folder because the engine reads and writes
//! plain files.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, LazyLock, Mutex};
use std::time::SystemTime;

use anyhow::Context;
use bytes::Bytes;
use futures::TryStreamExt;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};

use super::bridge::Bridge;
use super::layout::DataLayout;

/// A job's local working paths while a worker runs it.
pub struct Staged {
    pub input_dir: PathBuf,
    pub output_dir: PathBuf,
    pub checkpoint_path: PathBuf,
    /// Identity of the checkpoint file last uploaded.
    uploaded: Mutex<Option<Stamp>>,
}

/// An output file as the API sends it.
pub enum OutputBody {
    /// A file on local disk (streamed).
    File(PathBuf),
    /// The whole object.
    Bytes(Bytes),
}

pub enum JobFiles {
    /// `jobs/<id>/...` under the data folder (`DataLayout`).
    Folder(DataLayout),
    /// Objects `jobs/<id>/{inputs/*,outputs/*,checkpoint.bin}`, shared by replicas.
    Objects(ObjectFiles),
}

pub struct ObjectFiles {
    store: Arc<dyn ObjectStore>,
    /// Where this replica stages jobs (`jobs/<id>/...` as in a data folder) and keeps ZIPs.
    cache: DataLayout,
    bridge: Arc<Bridge>,
}

fn job_prefix(id: &str) -> ObjectPath {
    ObjectPath::from(format!("jobs/{id}"))
}

fn object(id: &str, rel: &str) -> ObjectPath {
    ObjectPath::from(format!("jobs/{id}/{rel}"))
}

/// `--files`: a URL (`s3://bucket/prefix`, `gs://...`, `az://...`, `file:///path`) or a
/// local folder path.
pub fn open_object_store(spec: &str) -> anyhow::Result<Arc<dyn ObjectStore>> {
    if spec.contains("://") {
        let url =
            url::Url::parse(spec).with_context(|| format!("--files `{spec}` is not a URL"))?;
        if url.scheme() == "file" {
            let path = url
                .to_file_path()
                .map_err(|_| anyhow::anyhow!("--files `{spec}`: not a local path"))?;
            return local_store(&path);
        }
        let (store, prefix) =
            object_store::parse_url_opts(&url, std::env::vars()).with_context(|| {
                format!(
                    "--files `{spec}`: this build supports file:// and local paths{}",
                    if cfg!(feature = "cloud") {
                        ", s3://, gs://, az://"
                    } else {
                        " (S3, GCS and Azure need `--features cloud`)"
                    }
                )
            })?;
        let store: Arc<dyn ObjectStore> = Arc::from(store);
        if prefix.as_ref().is_empty() {
            return Ok(store);
        }
        return Ok(Arc::new(object_store::prefix::PrefixStore::new(
            store, prefix,
        )));
    }
    local_store(Path::new(spec))
}

fn local_store(path: &Path) -> anyhow::Result<Arc<dyn ObjectStore>> {
    std::fs::create_dir_all(path).with_context(|| format!("creating {}", path.display()))?;
    let fs = object_store::local::LocalFileSystem::new_with_prefix(path)
        .with_context(|| format!("opening {}", path.display()))?;
    Ok(Arc::new(fs.with_automatic_cleanup(true)))
}

impl JobFiles {
    pub fn objects(
        store: Arc<dyn ObjectStore>,
        cache: DataLayout,
        bridge: Arc<Bridge>,
    ) -> JobFiles {
        JobFiles::Objects(ObjectFiles {
            store,
            cache,
            bridge,
        })
    }

    /// The local folder: the data folder, or the replica's cache.
    pub fn layout(&self) -> &DataLayout {
        match self {
            JobFiles::Folder(l) => l,
            JobFiles::Objects(o) => &o.cache,
        }
    }

    /// Store a new job's uploads (and, in a folder, its empty outputs folder).
    pub fn store_inputs(&self, id: &str, inputs: &[(String, Bytes)]) -> anyhow::Result<()> {
        match self {
            JobFiles::Folder(layout) => {
                let dir = layout.inputs(id);
                std::fs::create_dir_all(&dir)?;
                std::fs::create_dir_all(layout.outputs(id))?;
                for (name, bytes) in inputs {
                    std::fs::write(dir.join(name), bytes)?;
                }
                Ok(())
            }
            JobFiles::Objects(o) => {
                let store = o.store.clone();
                let items: Vec<(ObjectPath, Bytes)> = inputs
                    .iter()
                    .map(|(name, b)| (object(id, &format!("inputs/{name}")), b.clone()))
                    .collect();
                o.bridge.wait(async move {
                    for (path, bytes) in items {
                        store.put(&path, PutPayload::from(bytes)).await?;
                    }
                    Ok::<_, object_store::Error>(())
                })?;
                Ok(())
            }
        }
    }

    /// Remove every file of the job (and this replica's cached copies).
    pub fn remove(&self, id: &str) -> anyhow::Result<()> {
        let local = self.layout().job_dir(id);
        if let Err(e) = std::fs::remove_dir_all(&local) {
            if e.kind() != std::io::ErrorKind::NotFound {
                return Err(anyhow::Error::new(e).context(format!("removing {}", local.display())));
            }
        }
        if let JobFiles::Objects(o) = self {
            let store = o.store.clone();
            let prefix = job_prefix(id);
            o.bridge.wait(async move {
                let paths: Vec<ObjectPath> = store
                    .list(Some(&prefix))
                    .map_ok(|m| m.location)
                    .try_collect()
                    .await?;
                for p in paths {
                    match store.delete(&p).await {
                        Ok(()) | Err(object_store::Error::NotFound { .. }) => {}
                        Err(e) => return Err(e),
                    }
                }
                Ok::<_, object_store::Error>(())
            })?;
        }
        Ok(())
    }

    /// Local paths to run the job with. From an object store, the inputs, the outputs written
    /// so far (previews) and the checkpoint are copied into the cache first, so a job taken
    /// over from another replica resumes where that one's last uploaded checkpoint left it.
    pub fn stage(&self, id: &str) -> anyhow::Result<Staged> {
        let layout = self.layout();
        let staged = Staged {
            input_dir: layout.inputs(id),
            output_dir: layout.outputs(id),
            checkpoint_path: layout.checkpoint(id),
            uploaded: Mutex::new(None),
        };
        let JobFiles::Objects(o) = self else {
            std::fs::create_dir_all(&staged.output_dir)
                .context("cannot create the output directory")?;
            return Ok(staged);
        };
        let dir = layout.job_dir(id);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&staged.input_dir)?;
        std::fs::create_dir_all(&staged.output_dir)?;
        let store = o.store.clone();
        let prefix = job_prefix(id);
        let objects: Vec<(String, Bytes)> = o.bridge.wait(async move {
            let metas: Vec<_> = store.list(Some(&prefix)).try_collect().await?;
            let mut out = Vec::new();
            for m in metas {
                let Some(rel) = m.location.prefix_match(&prefix) else {
                    continue;
                };
                let rel: Vec<String> = rel.map(|p| p.as_ref().to_string()).collect();
                let bytes = store.get(&m.location).await?.bytes().await?;
                out.push((rel.join("/"), bytes));
            }
            Ok::<_, object_store::Error>(out)
        })?;
        for (rel, bytes) in objects {
            // Names come from this service's own uploads; anything else is not staged.
            if rel
                .split('/')
                .any(|c| c.is_empty() || c == "." || c == "..")
            {
                continue;
            }
            let path = dir.join(&rel);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent)?;
            }
            std::fs::write(&path, &bytes).with_context(|| format!("staging {rel}"))?;
        }
        *staged.uploaded.lock().unwrap_or_else(|p| p.into_inner()) = mtime(&staged.checkpoint_path);
        Ok(staged)
    }

    /// Upload the checkpoint if the engine wrote a new one since the last upload (it writes
    /// them atomically, so any moment's file is whole).
    pub fn sync_checkpoint(&self, id: &str, staged: &Staged) -> anyhow::Result<()> {
        let JobFiles::Objects(o) = self else {
            return Ok(());
        };
        let Some(now) = mtime(&staged.checkpoint_path) else {
            return Ok(());
        };
        let mut last = staged.uploaded.lock().unwrap_or_else(|p| p.into_inner());
        if *last == Some(now) {
            return Ok(());
        }
        let bytes = Bytes::from(std::fs::read(&staged.checkpoint_path)?);
        o.put(object(id, "checkpoint.bin"), bytes)?;
        *last = Some(now);
        Ok(())
    }

    /// Upload one output file (a preview, as soon as it is written).
    pub fn publish(&self, id: &str, staged: &Staged, rel: &str) -> anyhow::Result<()> {
        let JobFiles::Objects(o) = self else {
            return Ok(());
        };
        let bytes = Bytes::from(std::fs::read(staged.output_dir.join(rel))?);
        o.put(object(id, &format!("outputs/{rel}")), bytes)
    }

    /// Upload every output of a finished job, and drop its checkpoint.
    pub fn publish_outputs(&self, id: &str, staged: &Staged) -> anyhow::Result<()> {
        let JobFiles::Objects(o) = self else {
            return Ok(());
        };
        let mut rels = Vec::new();
        collect_files(&staged.output_dir, &staged.output_dir, &mut rels)?;
        for rel in rels {
            self.publish(id, staged, &rel)?;
        }
        let store = o.store.clone();
        let path = object(id, "checkpoint.bin");
        o.bridge.wait(async move {
            match store.delete(&path).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(e),
            }
        })?;
        Ok(())
    }

    /// Drop the local copy of a job that stopped running here.
    pub fn unstage(&self, id: &str) {
        if let JobFiles::Objects(o) = self {
            let _ = std::fs::remove_dir_all(o.cache.job_dir(id));
        }
    }

    /// An output file of the job, if it exists. `rel` is a checked relative name.
    pub async fn output(&self, id: &str, rel: &str) -> Option<OutputBody> {
        match self {
            JobFiles::Folder(layout) => {
                let path = layout.outputs(id).join(rel);
                let is_file = tokio::fs::metadata(&path)
                    .await
                    .map(|m| m.is_file())
                    .unwrap_or(false);
                is_file.then_some(OutputBody::File(path))
            }
            JobFiles::Objects(o) => {
                let store = o.store.clone();
                let path = object(id, &format!("outputs/{rel}"));
                let got = o
                    .bridge
                    .run(async move { store.get(&path).await?.bytes().await })
                    .await;
                match got {
                    Ok(Ok(bytes)) => Some(OutputBody::Bytes(bytes)),
                    _ => None,
                }
            }
        }
    }

    /// Sizes of the job's output files `names`, in order (`None` where one is missing).
    pub async fn output_sizes(&self, id: &str, names: Vec<String>) -> Vec<Option<u64>> {
        match self {
            JobFiles::Folder(layout) => {
                let out = layout.outputs(id);
                names
                    .iter()
                    .map(|n| std::fs::metadata(out.join(n)).ok().map(|m| m.len()))
                    .collect()
            }
            JobFiles::Objects(o) => {
                let store = o.store.clone();
                let id = id.to_string();
                let n = names.len();
                o.bridge
                    .run(async move {
                        let mut sizes = Vec::new();
                        for name in names {
                            let path = object(&id, &format!("outputs/{name}"));
                            sizes.push(store.head(&path).await.ok().map(|m| m.size));
                        }
                        sizes
                    })
                    .await
                    .unwrap_or_else(|_| vec![None; n])
            }
        }
    }

    /// A local folder holding all the outputs of a finished job (for the ZIP): the outputs
    /// folder itself, or a copy in the cache.
    pub async fn outputs_folder(&self, id: &str) -> anyhow::Result<PathBuf> {
        match self {
            JobFiles::Folder(layout) => Ok(layout.outputs(id)),
            JobFiles::Objects(o) => {
                let dir = o.cache.job_dir(id).join("result");
                let store = o.store.clone();
                let prefix = object(id, "outputs");
                let target = dir.clone();
                o.bridge
                    .run(async move {
                        let metas: Vec<_> = store.list(Some(&prefix)).try_collect().await?;
                        let tmp =
                            target.with_extension(format!("{}.tmp", uuid::Uuid::new_v4().simple()));
                        let _ = tokio::fs::remove_dir_all(&tmp).await;
                        for m in metas {
                            let Some(rel) = m.location.prefix_match(&prefix) else {
                                continue;
                            };
                            let rel: Vec<String> = rel.map(|p| p.as_ref().to_string()).collect();
                            if rel.iter().any(|c| c.is_empty() || c == "." || c == "..") {
                                continue;
                            }
                            let path = tmp.join(rel.join("/"));
                            if let Some(parent) = path.parent() {
                                tokio::fs::create_dir_all(parent).await?;
                            }
                            let bytes = store.get(&m.location).await?.bytes().await?;
                            tokio::fs::write(&path, &bytes).await?;
                        }
                        tokio::fs::create_dir_all(&tmp).await?;
                        let _ = tokio::fs::remove_dir_all(&target).await;
                        tokio::fs::rename(&tmp, &target).await?;
                        Ok::<_, anyhow::Error>(())
                    })
                    .await??;
                Ok(dir)
            }
        }
    }

    /// The job's result ZIP (kept in the data folder, or in this replica's cache), built on its
    /// first request. Concurrent first requests wait for one build, and the archive is written
    /// under a name of its own and renamed into place, so every reader gets a whole archive.
    pub async fn result_zip(&self, id: &str) -> anyhow::Result<PathBuf> {
        let target = self.layout().result_zip(id);
        if target.is_file() {
            return Ok(target);
        }
        let lock = ZIP_BUILDS
            .lock()
            .unwrap()
            .entry(id.to_string())
            .or_default()
            .clone();
        let built = async {
            let _one_build = lock.lock().await;
            if target.is_file() {
                return Ok(());
            }
            let outputs = self.outputs_folder(id).await?;
            let t = target.clone();
            tokio::task::spawn_blocking(move || write_zip(&outputs, &t))
                .await
                .context("the zip task")?
        }
        .await;
        ZIP_BUILDS.lock().unwrap().remove(id);
        built.map(|()| target)
    }
}

/// Jobs whose result ZIP this process is building, each with the lock its first downloads share.
static ZIP_BUILDS: LazyLock<Mutex<HashMap<String, Arc<tokio::sync::Mutex<()>>>>> =
    LazyLock::new(Default::default);

/// Zip every file under `dir` (relative names, sorted) into `target`, via a temporary file of its
/// own and a rename.
fn write_zip(dir: &Path, target: &Path) -> anyhow::Result<()> {
    let mut files = Vec::new();
    collect_files(dir, dir, &mut files)?;
    files.sort();
    let tmp = target.with_extension(format!("zip.{}.tmp", uuid::Uuid::new_v4().simple()));
    let written = (|| {
        let mut zip = zip::ZipWriter::new(std::fs::File::create(&tmp)?);
        for rel in &files {
            // PNG, JPEG, EXR and WebP are compressed already; deflating them again only costs time.
            let ext = rel.rsplit('.').next().unwrap_or("").to_ascii_lowercase();
            let method = match ext.as_str() {
                "png" | "jpg" | "jpeg" | "exr" | "webp" => zip::CompressionMethod::Stored,
                _ => zip::CompressionMethod::Deflated,
            };
            let opts = zip::write::SimpleFileOptions::default()
                .compression_method(method)
                .last_modified_time(zip_time(&dir.join(rel)))
                .large_file(true);
            zip.start_file(rel.as_str(), opts)?;
            let mut f = std::fs::File::open(dir.join(rel))?;
            std::io::copy(&mut f, &mut zip)?;
        }
        zip.finish()?.flush()?;
        std::fs::rename(&tmp, target)?;
        anyhow::Ok(())
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// A file's modification time (UTC) as a ZIP timestamp; the ZIP default would be 1980-01-01.
fn zip_time(path: &Path) -> zip::DateTime {
    let t = std::fs::metadata(path)
        .and_then(|m| m.modified())
        .map(time::OffsetDateTime::from)
        .unwrap_or_else(|_| time::OffsetDateTime::now_utc());
    zip::DateTime::from_date_and_time(
        t.year() as u16,
        t.month() as u8,
        t.day(),
        t.hour(),
        t.minute(),
        t.second(),
    )
    .unwrap_or_default()
}

impl ObjectFiles {
    fn put(&self, path: ObjectPath, bytes: Bytes) -> anyhow::Result<()> {
        let store = self.store.clone();
        self.bridge
            .wait(async move { store.put(&path, PutPayload::from(bytes)).await })
            .context("uploading a job file")?;
        Ok(())
    }
}

/// A file's modification time and inode: the engine replaces its checkpoint by a rename, so
/// every new checkpoint has a new inode even within one clock tick.
type Stamp = (SystemTime, u64);

fn mtime(path: &Path) -> Option<Stamp> {
    let m = std::fs::metadata(path).ok()?;
    #[cfg(unix)]
    let ino = std::os::unix::fs::MetadataExt::ino(&m);
    #[cfg(not(unix))]
    let ino = m.len();
    Some((m.modified().ok()?, ino))
}

/// Relative names (with `/`) of every file under `dir`.
pub fn collect_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let path = entry.path();
        if entry.file_type()?.is_dir() {
            collect_files(root, &path, out)?;
        } else if let Ok(rel) = path.strip_prefix(root) {
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zip_entries_carry_the_files_dates() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("report.json"), b"{}").unwrap();
        let target = dir.path().join("out.zip");
        write_zip(dir.path(), &target).unwrap();
        let mut z = zip::ZipArchive::new(std::fs::File::open(&target).unwrap()).unwrap();
        let entry = z.by_name("report.json").unwrap();
        let year = time::OffsetDateTime::now_utc().year() as u16;
        assert!(
            entry.last_modified().unwrap().year() + 1 >= year,
            "{:?}",
            entry.last_modified()
        );
    }
}
