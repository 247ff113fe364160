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
    runtime: Arc<IoRuntime>,
}

/// The facade's own runtime. Dropped without waiting, so a `Storage` may be dropped anywhere,
/// including inside another runtime's task (the coordinator's).
struct IoRuntime(Option<tokio::runtime::Runtime>);

impl IoRuntime {
    fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        match &self.0 {
            Some(rt) => rt.block_on(f),
            None => unreachable!("the runtime lives until drop"),
        }
    }
}

impl Drop for IoRuntime {
    fn drop(&mut self) {
        if let Some(rt) = self.0.take() {
            rt.shutdown_background();
        }
    }
}

impl std::fmt::Debug for Storage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Storage").field("url", &self.url).finish()
    }
}

/// Hex SHA-256 of a byte string (how shard and checkpoint files are verified after a read).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// One object by its own URL or path (a map or tokenizer file a config names).
pub fn get_url(location: &str) -> Result<Vec<u8>> {
    let trimmed = location.trim_end_matches('/');
    let (dir, name) = trimmed.rsplit_once('/').unwrap_or((".", trimmed));
    let dir = if dir.is_empty() || dir.ends_with(':') { format!("{dir}/") } else { dir.to_string() };
    Storage::open(&dir)?.get(name)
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

/// Bounds on requests to remote stores.
#[derive(Clone, Copy, Debug)]
pub struct StorageOptions {
    /// Per-request timeout, and the bound on all retries of one request (with backoff).
    pub timeout: std::time::Duration,
    /// Retries of a transient failure.
    pub max_retries: usize,
}

impl Default for StorageOptions {
    fn default() -> Self {
        StorageOptions { timeout: std::time::Duration::from_secs(120), max_retries: 5 }
    }
}

/// Multipart part size for large objects.
pub const PART_BYTES: usize = 8 << 20;
/// Parts of one object in flight at once.
pub const PARTS_IN_FLIGHT: usize = 4;

/// The store for a URL: cloud schemes take credentials and endpoints from the usual
/// environment variables (`AWS_*`, `GOOGLE_*`, `AZURE_*`); a plain-HTTP S3 endpoint (a local
/// server) is allowed when `AWS_ALLOW_HTTP=true` or the endpoint is `http://`.
fn build_store(
    url: &url::Url,
    opts: &StorageOptions,
) -> std::result::Result<(Box<dyn ObjectStore>, Path), object_store::Error> {
    use object_store::{BackoffConfig, ClientOptions, RetryConfig};
    let retry =
        RetryConfig { backoff: BackoffConfig::default(), max_retries: opts.max_retries, retry_timeout: opts.timeout };
    let path = || Path::from_url_path(url.path());
    match url.scheme() {
        "s3" | "s3a" => {
            let endpoint =
                std::env::var("AWS_ENDPOINT").or_else(|_| std::env::var("AWS_ENDPOINT_URL")).unwrap_or_default();
            let allow_http = endpoint.starts_with("http://")
                || std::env::var("AWS_ALLOW_HTTP").is_ok_and(|v| v.eq_ignore_ascii_case("true"));
            let mut b = object_store::aws::AmazonS3Builder::from_env()
                .with_url(url.as_str())
                .with_retry(retry)
                .with_client_options(ClientOptions::new().with_timeout(opts.timeout).with_allow_http(allow_http));
            if !endpoint.is_empty() {
                b = b.with_endpoint(endpoint);
            }
            Ok((Box::new(b.build()?), path()?))
        }
        "gs" => {
            let b = object_store::gcp::GoogleCloudStorageBuilder::from_env()
                .with_url(url.as_str())
                .with_retry(retry)
                .with_client_options(ClientOptions::new().with_timeout(opts.timeout));
            Ok((Box::new(b.build()?), path()?))
        }
        "az" | "abfs" | "abfss" | "azure" | "adl" => {
            let b = object_store::azure::MicrosoftAzureBuilder::from_env()
                .with_url(url.as_str())
                .with_retry(retry)
                .with_client_options(ClientOptions::new().with_timeout(opts.timeout));
            Ok((Box::new(b.build()?), path()?))
        }
        _ => object_store::parse_url(url),
    }
}

impl Storage {
    /// Open the store at `location` (URL or path) with default bounds. Local directories are created.
    pub fn open(location: &str) -> Result<Self> {
        Self::open_with(location, &StorageOptions::default())
    }

    /// Open the store at `location` with explicit request bounds.
    pub fn open_with(location: &str, opts: &StorageOptions) -> Result<Self> {
        let url = resolve_url(location)?;
        if url.scheme() == "file" {
            let dir = url.to_file_path().map_err(|_| Error::Invalid(format!("{location}: bad file URL")))?;
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        let (store, root) =
            build_store(&url, opts).map_err(|source| Error::Storage { url: url.to_string(), source })?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::Invalid(format!("cannot start the I/O runtime: {e}")))?;
        Ok(Storage {
            store: Arc::from(store),
            root,
            url: url.to_string().trim_end_matches('/').to_string(),
            runtime: Arc::new(IoRuntime(Some(runtime))),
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

    /// Write a possibly large object: multipart upload in `PART_BYTES` parts with
    /// `PARTS_IN_FLIGHT` in flight (small objects go in one put). Aborted on failure, so no
    /// partial object becomes visible.
    pub fn put_large(&self, rel: &str, bytes: Vec<u8>) -> Result<()> {
        if bytes.len() <= PART_BYTES {
            return self.put(rel, bytes);
        }
        let path = self.path(rel);
        self.runtime
            .block_on(async {
                let upload = self.store.put_multipart(&path).await?;
                let mut writer = object_store::WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
                for part in bytes.chunks(PART_BYTES) {
                    if let Err(e) = writer.wait_for_capacity(PARTS_IN_FLIGHT).await {
                        let _ = writer.abort().await;
                        return Err(e);
                    }
                    writer.write(part);
                }
                writer.finish().await.map(|_| ())
            })
            .map_err(self.err(rel))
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

    /// Read bytes `range` of an object (a ranged GET: how a file's tensors are read one by one
    /// without fetching the whole file). A range past the end is an error naming the object.
    pub fn get_range(&self, rel: &str, range: std::ops::Range<u64>) -> Result<Vec<u8>> {
        let path = self.path(rel);
        let want = range.end.saturating_sub(range.start);
        let bytes = self.runtime.block_on(self.store.get_range(&path, range.clone())).map_err(self.err(rel))?;
        if bytes.len() as u64 != want {
            return Err(Error::format(
                self.url_of(rel),
                format!(
                    "bytes {}..{} asked, {} came back (the object is shorter)",
                    range.start,
                    range.end,
                    bytes.len()
                ),
            ));
        }
        Ok(bytes.to_vec())
    }

    /// Size in bytes of one object.
    pub fn size(&self, rel: &str) -> Result<u64> {
        let path = self.path(rel);
        Ok(self.runtime.block_on(self.store.head(&path)).map_err(self.err(rel))?.size)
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

    /// Names of the immediate "directories" under `rel` that hold objects, sorted.
    pub fn list_dirs(&self, rel: &str) -> Result<Vec<String>> {
        let path = self.path(rel);
        let listing = self.runtime.block_on(self.store.list_with_delimiter(Some(&path)));
        let listing = match listing {
            Ok(l) => l,
            Err(object_store::Error::NotFound { .. }) => return Ok(Vec::new()),
            Err(e) => return Err(self.err(rel)(e)),
        };
        // Only prefixes that still hold objects: some S3 servers (SeaweedFS) keep listing a
        // "directory" after everything in it was deleted.
        let mut names = Vec::new();
        for prefix in &listing.common_prefixes {
            use futures::StreamExt;
            let holds_objects = self
                .runtime
                .block_on(async { self.store.list(Some(prefix)).next().await })
                .is_some_and(|first| first.is_ok());
            if holds_objects && let Some(name) = prefix.filename() {
                names.push(name.to_string());
            }
        }
        names.sort();
        Ok(names)
    }

    /// Sizes in bytes of the objects directly under `rel` (not in its "directories"), by name:
    /// one listing, however many objects.
    pub fn object_sizes(&self, rel: &str) -> Result<std::collections::BTreeMap<String, u64>> {
        let path = self.path(rel);
        let listing = match self.runtime.block_on(self.store.list_with_delimiter(Some(&path))) {
            Ok(l) => l,
            Err(object_store::Error::NotFound { .. }) => return Ok(Default::default()),
            Err(e) => return Err(self.err(rel)(e)),
        };
        Ok(listing
            .objects
            .into_iter()
            .filter_map(|meta| Some((meta.location.filename()?.to_string(), meta.size)))
            .collect())
    }

    /// Delete one object (absent is fine).
    pub fn delete(&self, rel: &str) -> Result<()> {
        let path = self.path(rel);
        match self.runtime.block_on(self.store.delete(&path)) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.err(rel)(e)),
        }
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
            .map_err(self.err(rel))?;
        // A local store keeps empty directories, which would still be listed as "dirs".
        if let Ok(url) = url::Url::parse(&self.url_of(rel))
            && url.scheme() == "file"
            && let Ok(dir) = url.to_file_path()
            && dir.is_dir()
        {
            std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        Ok(())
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
