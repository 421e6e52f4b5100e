//! One error type for the crate. Every variant names the file (and where it applies the field) so a
//! user can find the bad input without a debugger.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: cannot read parquet: {message}")]
    Parquet { path: PathBuf, message: String },
    #[error("{path}: cannot write parquet: {message}")]
    ParquetWrite { path: PathBuf, message: String },
    /// A file parsed, but a field in it is missing or disagrees with what was expected.
    #[error("{path}: field `{field}`: {message}")]
    Field {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{path}: video: {message}")]
    Video { path: PathBuf, message: String },
    #[error("{path}: image: {message}")]
    Image { path: PathBuf, message: String },
    /// A recording (ROS bag, MCAP) that cannot be parsed at some byte offset or record.
    #[error("{path}: {at}: {message}")]
    Record {
        path: PathBuf,
        /// Where: `byte N`, `record N`, `message N`.
        at: String,
        message: String,
    },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// Runs `f`, reporting a panic as its message instead of unwinding: for third-party code that
/// panics on corrupt input (the parquet reader), and for the robustness tests.
pub fn no_panic<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "a panic".into())
    })
}

impl DataError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub fn field(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Self::Field {
            path: path.into(),
            field: field.into(),
            message: message.into(),
        }
    }

    pub fn record(
        path: impl Into<PathBuf>,
        at: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Self::Record {
            path: path.into(),
            at: at.into(),
            message: message.into(),
        }
    }

    pub fn parquet(path: impl Into<PathBuf>, message: impl ToString) -> Self {
        Self::Parquet {
            path: path.into(),
            message: message.to_string(),
        }
    }

    pub fn parquet_write(path: impl Into<PathBuf>, message: impl ToString) -> Self {
        Self::ParquetWrite {
            path: path.into(),
            message: message.to_string(),
        }
    }
}

/// A command's exit: success, or `Error: ` and the error with each cause once ([`report`]) on
/// stderr, and exit code 1.
pub fn exit_code<E>(r: std::result::Result<(), E>) -> std::process::ExitCode
where
    E: AsRef<dyn std::error::Error + Send + Sync + 'static>,
{
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {}", report(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}

/// An error and its causes in one line, each cause once: our errors already print their
/// source (`PATH: No space left on device`), which a plain walk of the chain would repeat.
pub fn report(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        cause = c.source();
    }
    out
}

/// Reads a JSON file into `T`, with errors that name the file.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    serde_json::from_str(&text).map_err(|source| DataError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// The directory that holds `path` (the working directory for a bare file name), created: where a
/// file or directory is written before it is renamed to `path`.
pub fn create_parent(path: &std::path::Path) -> Result<&std::path::Path> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    Ok(dir)
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so a
/// crash never leaves a half-written file behind.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = create_parent(path)?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| DataError::io(dir, e))?;
    // The file's own error (tempfile's Write adds its temporary name to it).
    tmp.as_file_mut()
        .write_all(bytes)
        .map_err(|e| DataError::io(path, e))?;
    readable(tmp.as_file());
    tmp.persist(path)
        .map_err(|e| DataError::io(path, e.error))?;
    Ok(())
}

/// tempfile creates 0600 files; what act-data writes is as readable as any other file.
pub(crate) fn readable(file: &std::fs::File) {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let _ = file.set_permissions(std::fs::Permissions::from_mode(0o644));
    }
}
