//! Object storage by URL (`file://`, `memory://`, and the cloud schemes object_store was built
//! with) or by plain local path, behind a small synchronous facade for the training loop.
//!
//! Datasets and checkpoints are only ever read and written through this, so moving a job from
//! a local directory to a bucket is a config change.

use std::sync::Arc;

use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};

use crate::{Error, Result};

/// A prefix in an object store; cheap to clone.
#[derive(Clone)]
pub struct Storage {
    store: Arc<dyn ObjectStore>,
    root: Path,
    url: String,
    runtime: Arc<tokio::runtime::Runtime>,
}

impl std::fmt::Debug for Storage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Storage").field("url", &self.url).finish()
    }
}

/// Turn a plain path (relative to the working directory) or URL into a URL.
pub fn resolve_url(location: &str) -> Result<url::Url> {
    if location.contains("://") {
        return url::Url::parse(location).map_err(|e| Error::Invalid(format!("{location}: not a valid URL: {e}")));
    }
    let path = std::path::Path::new(location);
    let absolute = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().map_err(|e| Error::io(".", e))?.join(path)
    };
    url::Url::from_directory_path(&absolute)
        .map_err(|_| Error::Invalid(format!("{location}: cannot be made into a file:// URL")))
}

impl Storage {
    /// Open the store at `location` (URL or path). Local directories are created.
    pub fn open(location: &str) -> Result<Self> {
        let url = resolve_url(location)?;
        if url.scheme() == "file" {
            let dir = url.to_file_path().map_err(|_| Error::Invalid(format!("{location}: bad file URL")))?;
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        let (store, root) =
            object_store::parse_url(&url).map_err(|source| Error::Storage { url: url.to_string(), source })?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::Invalid(format!("cannot start the I/O runtime: {e}")))?;
        Ok(Storage {
            store: Arc::from(store),
            root,
            url: url.to_string().trim_end_matches('/').to_string(),
            runtime: Arc::new(runtime),
        })
    }

    /// The URL of this prefix.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The URL of an object under this prefix.
    pub fn url_of(&self, rel: &str) -> String {
        format!("{}/{}", self.url, rel)
    }

    /// A sub-prefix sharing the connection.
    pub fn child(&self, rel: &str) -> Storage {
        Storage { root: self.path(rel), url: self.url_of(rel), ..self.clone() }
    }

    fn path(&self, rel: &str) -> Path {
        rel.split('/').filter(|p| !p.is_empty()).fold(self.root.clone(), |p, part| p.clone().join(part))
    }

    fn err(&self, rel: &str) -> impl Fn(object_store::Error) -> Error + '_ {
        let url = self.url_of(rel);
        move |source| Error::Storage { url: url.clone(), source }
    }

    /// Write an object (atomic for a single put).
    pub fn put(&self, rel: &str, bytes: Vec<u8>) -> Result<()> {
        let path = self.path(rel);
        self.runtime.block_on(self.store.put(&path, PutPayload::from(bytes))).map_err(self.err(rel))?;
        Ok(())
    }

    /// Write an object only if it does not exist yet; `Ok(false)` if it already did.
    pub fn put_if_absent(&self, rel: &str, bytes: Vec<u8>) -> Result<bool> {
        let path = self.path(rel);
        let opts = PutOptions { mode: PutMode::Create, ..PutOptions::default() };
        match self.runtime.block_on(self.store.put_opts(&path, PutPayload::from(bytes), opts)) {
            Ok(_) => Ok(true),
            Err(object_store::Error::AlreadyExists { .. }) => Ok(false),
            Err(e) => Err(self.err(rel)(e)),
        }
    }

    /// Read a whole object.
    pub fn get(&self, rel: &str) -> Result<Vec<u8>> {
        let path = self.path(rel);
        let bytes =
            self.runtime.block_on(async { self.store.get(&path).await?.bytes().await }).map_err(self.err(rel))?;
        Ok(bytes.to_vec())
    }

    /// Whether an object exists.
    pub fn exists(&self, rel: &str) -> Result<bool> {
        let path = self.path(rel);
        match self.runtime.block_on(self.store.head(&path)) {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(self.err(rel)(e)),
        }
    }

    /// Names of the immediate "directories" under `rel`, sorted.
    pub fn list_dirs(&self, rel: &str) -> Result<Vec<String>> {
        let path = self.path(rel);
        let listing = self.runtime.block_on(self.store.list_with_delimiter(Some(&path)));
        let listing = match listing {
            Ok(l) => l,
            Err(object_store::Error::NotFound { .. }) => return Ok(Vec::new()),
            Err(e) => return Err(self.err(rel)(e)),
        };
        let mut names: Vec<String> =
            listing.common_prefixes.iter().filter_map(|p| p.filename().map(str::to_string)).collect();
        names.sort();
        Ok(names)
    }

    /// Delete every object under `rel`.
    pub fn delete_prefix(&self, rel: &str) -> Result<()> {
        use futures::TryStreamExt;
        let path = self.path(rel);
        self.runtime
            .block_on(async {
                let objects: Vec<_> = self.store.list(Some(&path)).try_collect().await?;
                for meta in objects {
                    self.store.delete(&meta.location).await?;
                }
                Ok::<_, object_store::Error>(())
            })
            .map_err(self.err(rel))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_store_round_trips_lists_and_refuses_a_second_create() {
        let dir = tempfile::tempdir().unwrap();
        let s = Storage::open(dir.path().to_str().unwrap()).unwrap();
        assert!(s.url().starts_with("file://"));
        s.put("a/step-1/x.bin", vec![1, 2, 3]).unwrap();
        s.put("a/step-2/x.bin", vec![4]).unwrap();
        assert_eq!(s.get("a/step-1/x.bin").unwrap(), vec![1, 2, 3]);
        assert!(s.exists("a/step-2/x.bin").unwrap());
        assert!(!s.exists("a/step-3/x.bin").unwrap());
        assert_eq!(s.list_dirs("a").unwrap(), vec!["step-1".to_string(), "step-2".to_string()]);
        assert!(s.put_if_absent("a/m.json", vec![1]).unwrap());
        assert!(!s.put_if_absent("a/m.json", vec![2]).unwrap());
        assert_eq!(s.get("a/m.json").unwrap(), vec![1]);
        let child = s.child("a/step-1");
        assert_eq!(child.get("x.bin").unwrap(), vec![1, 2, 3]);
        s.delete_prefix("a/step-1").unwrap();
        assert!(!s.exists("a/step-1/x.bin").unwrap());
        let err = s.get("missing.bin").unwrap_err().to_string();
        assert!(err.contains("missing.bin"), "{err}");
    }

    #[test]
    fn memory_store_works_by_url() {
        let s = Storage::open("memory:///").unwrap();
        s.put("k", vec![9]).unwrap();
        assert_eq!(s.get("k").unwrap(), vec![9]);
    }
}
