//! The ONNX Runtime shared library (loaded at run time), the process's one ORT environment, and session
//! settings.
//!
//! `ort` is built with `load-dynamic`: nothing is linked or downloaded at build time. The library is looked for,
//! in order, at the path given to [`SessionSettings::with_library`], at `$ORT_DYLIB_PATH`, and where
//! `scripts/fixtures.sh` installs it (`$AMBRES_FIXTURES/onnxruntime/libonnxruntime.so.1.32.0`, with
//! `$AMBRES_FIXTURES` defaulting to `$AMBRES_CACHE/fixtures` or `~/.cache/ambres/fixtures`). One library is
//! loaded per process; it must be ONNX Runtime 1.31 or newer (the API version `ort` 2.0.0-rc.15 is built
//! against: `api-31`).

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ambres_core::Error;
use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;

/// The backend name used in errors.
pub(crate) const BACKEND: &str = "ort";

/// The ONNX Runtime version the fixtures install and the docs name.
pub const ONNXRUNTIME_VERSION: &str = "1.32.0";

/// How to get a library, appended to every "no usable library" error.
const INSTALL_HINT: &str = "install ONNX Runtime 1.32: `pip download --no-deps --only-binary :all: \
     --python-version 3.11 --platform manylinux_2_28_x86_64 onnxruntime==1.32.0`, unzip \
     `onnxruntime/capi/libonnxruntime.so.1.32.0` from the wheel and point ORT_DYLIB_PATH (or \
     SessionSettings::with_library) at it; `scripts/fixtures.sh` does this into $AMBRES_FIXTURES/onnxruntime";

/// An [`Error::Model`] from this backend, keeping ONNX Runtime's error as its source.
pub(crate) fn ort_error(
    message: impl Into<String>,
    source: impl std::error::Error + Send + Sync + 'static,
) -> Error {
    Error::model_with_source(BACKEND, message, source)
}

/// How much ONNX Runtime rewrites a graph before running it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[non_exhaustive]
pub enum GraphOptimization {
    /// No rewrites.
    Disabled,
    /// Constant folding and redundant-node removal.
    Basic,
    /// Basic plus node fusions.
    Extended,
    /// Everything, including layout optimisations (ONNX Runtime's default).
    #[default]
    All,
}

impl GraphOptimization {
    fn level(self) -> GraphOptimizationLevel {
        match self {
            GraphOptimization::Disabled => GraphOptimizationLevel::Disable,
            GraphOptimization::Basic => GraphOptimizationLevel::Level1,
            GraphOptimization::Extended => GraphOptimizationLevel::Level2,
            GraphOptimization::All => GraphOptimizationLevel::All,
        }
    }
}

/// Settings for the ONNX Runtime sessions a model or segmenter creates (once, at build time).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
#[must_use]
pub struct SessionSettings {
    library: Option<PathBuf>,
    threads: Option<usize>,
    optimization: GraphOptimization,
    spinning: Option<bool>,
}

impl SessionSettings {
    /// Defaults: the library from `$ORT_DYLIB_PATH` or the fixtures, ONNX Runtime's own thread count (the
    /// physical cores), every graph optimisation, ONNX Runtime's thread spinning.
    pub fn new() -> Self {
        SessionSettings::default()
    }

    /// Loads ONNX Runtime from this shared library (e.g. `libonnxruntime.so.1.32.0`).
    pub fn with_library(mut self, path: impl Into<PathBuf>) -> Self {
        self.library = Some(path.into());
        self
    }

    /// Intra-op threads per session (at least 1).
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = Some(threads);
        self
    }

    /// The graph optimisation level.
    pub fn with_optimization(mut self, optimization: GraphOptimization) -> Self {
        self.optimization = optimization;
        self
    }

    /// Whether a session's threads keep spinning for a while after a run, waiting for the next one
    /// (default: ONNX Runtime's, which spins). Turning it off helps when several sessions run one after
    /// another on few cores (a VLM's three graphs, then a segmenter): the next session's threads then do not
    /// wait for cores that the previous session's threads are spinning on.
    pub fn with_spinning(mut self, spinning: bool) -> Self {
        self.spinning = Some(spinning);
        self
    }

    /// Loads ONNX Runtime now, if this process has not yet (it is otherwise loaded when the first graph is
    /// opened), and returns the library's path.
    ///
    /// Errors: [`Error::ModelFile`] when no library is found, or the file is not an ONNX Runtime library, or
    /// its version is older than 1.31 (the message says how to install one); [`Error::Config`] when another
    /// library file is already loaded in this process.
    pub fn load_library(&self) -> Result<&'static Path, Error> {
        environment(self.library.as_deref())?;
        Ok(loaded_library().expect("the library is loaded"))
    }

    /// The thread count, when set.
    pub fn threads(&self) -> Option<usize> {
        self.threads
    }

    /// Opens the ONNX graph at `path` as an ONNX Runtime session with these settings, loading the library on
    /// first use. The segmenters and models of this crate open their graphs through here; it is public so
    /// that a program can run its own graphs (or the same graphs, as the benchmark's plain comparator does)
    /// with the same library and settings.
    ///
    /// Errors: [`Error::ModelFile`] when the file is missing or not a graph ONNX Runtime can load, or when
    /// no usable ONNX Runtime library is found; [`Error::Config`] for zero threads.
    pub fn open(&self, path: &Path) -> Result<Session, Error> {
        if self.threads == Some(0) {
            return Err(Error::config("ort: threads must be at least 1"));
        }
        if !path.is_file() {
            return Err(Error::model_file(path.to_path_buf(), "no such ONNX file"));
        }
        let env = environment(self.library.as_deref())?;
        let fail = |stage: &str, e: ort::Error| ort_error(format!("{stage}: {e}"), e);
        let mut builder = Session::builder(&env)
            .map_err(|e| fail("cannot create a session builder", e))?
            .with_optimization_level(self.optimization.level())
            .map_err(|e| fail("cannot set the optimisation level", e.into()))?;
        if let Some(threads) = self.threads {
            builder = builder
                .with_intra_threads(threads)
                .map_err(|e| fail("cannot set the thread count", e.into()))?
                .with_inter_threads(1)
                .map_err(|e| fail("cannot set the thread count", e.into()))?;
        }
        if let Some(spinning) = self.spinning {
            builder = builder
                .with_intra_op_spinning(spinning)
                .map_err(|e| fail("cannot set thread spinning", e.into()))?
                .with_inter_op_spinning(spinning)
                .map_err(|e| fail("cannot set thread spinning", e.into()))?;
        }
        builder.commit_from_file(path).map_err(|e| {
            Error::model_file(
                path.to_path_buf(),
                format!("ONNX Runtime cannot load it: {e}"),
            )
        })
    }
}

/// The library ONNX Runtime was loaded from in this process, and its environment.
struct Loaded {
    path: PathBuf,
    environment: Environment,
}

static LOADED: OnceLock<Loaded> = OnceLock::new();
static LOADING: Mutex<()> = Mutex::new(());

/// The fixture folder, as `scripts/fixtures.sh` sets it up: `$AMBRES_FIXTURES`, else `$AMBRES_CACHE/fixtures`,
/// else `~/.cache/ambres/fixtures`.
fn fixtures_dir() -> Option<PathBuf> {
    std::env::var_os("AMBRES_FIXTURES")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("AMBRES_CACHE").map(|c| PathBuf::from(c).join("fixtures")))
        .or_else(|| {
            std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/ambres/fixtures"))
        })
}

/// The library path to load: `explicit` when given, else `$ORT_DYLIB_PATH`, else the fixtures' copy.
pub(crate) fn locate_library(explicit: Option<&Path>) -> Result<PathBuf, Error> {
    let from_env = std::env::var_os("ORT_DYLIB_PATH")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from);
    locate_in(explicit, from_env, fixtures_dir())
}

fn locate_in(
    explicit: Option<&Path>,
    from_env: Option<PathBuf>,
    fixtures: Option<PathBuf>,
) -> Result<PathBuf, Error> {
    if let Some(path) = explicit.map(Path::to_path_buf).or(from_env) {
        if !path.is_file() {
            return Err(Error::model_file(
                path,
                format!("no ONNX Runtime library there; {INSTALL_HINT}"),
            ));
        }
        return Ok(path);
    }
    let fixture = fixtures.map(|dir| {
        dir.join("onnxruntime")
            .join(format!("libonnxruntime.so.{ONNXRUNTIME_VERSION}"))
    });
    match fixture {
        Some(path) if path.is_file() => Ok(path),
        Some(path) => Err(Error::model_file(
            &path,
            format!(
                "no ONNX Runtime library found (no library given, ORT_DYLIB_PATH unset, nothing at {}); \
                 {INSTALL_HINT}",
                path.display()
            ),
        )),
        None => Err(Error::model_file(
            PathBuf::from(format!("libonnxruntime.so.{ONNXRUNTIME_VERSION}")),
            format!(
                "no ONNX Runtime library found (no library given, ORT_DYLIB_PATH and HOME unset); {INSTALL_HINT}"
            ),
        )),
    }
}

/// Loads the library (once per process) and returns the environment. A later request for another library
/// file than the loaded one is an error: ONNX Runtime cannot be swapped inside a process.
pub(crate) fn environment(explicit: Option<&Path>) -> Result<Environment, Error> {
    if let Some(loaded) = LOADED.get() {
        return same_library(loaded, explicit).map(|()| loaded.environment.clone());
    }
    let _guard = LOADING.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(loaded) = LOADED.get() {
        return same_library(loaded, explicit).map(|()| loaded.environment.clone());
    }
    let path = locate_library(explicit)?;
    let builder = ort::init_from(&path).map_err(|e| {
        Error::model_file(
            path.clone(),
            format!("not a usable ONNX Runtime library: {e}; {INSTALL_HINT}"),
        )
    })?;
    let environment = builder
        .with_name("ambres")
        .with_telemetry(false)
        .build()
        .map_err(|e| {
            ort_error(
                format!("cannot create the ONNX Runtime environment: {e}"),
                e,
            )
        })?;
    tracing::debug!(library = %path.display(), version = ort::info(), "ONNX Runtime loaded");
    let loaded = LOADED.get_or_init(|| Loaded { path, environment });
    Ok(loaded.environment.clone())
}

fn same_library(loaded: &Loaded, explicit: Option<&Path>) -> Result<(), Error> {
    let Some(wanted) = explicit else {
        return Ok(());
    };
    let canonical = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    if canonical(wanted) == canonical(&loaded.path) {
        return Ok(());
    }
    Err(Error::config(format!(
        "ort: ONNX Runtime is already loaded from {} in this process; it cannot also load {} (one library \
         per process)",
        loaded.path.display(),
        wanted.display()
    )))
}

/// The path the library was loaded from, once it is.
pub fn loaded_library() -> Option<&'static Path> {
    LOADED.get().map(|l| l.path.as_path())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_explicit_path_wins_and_must_exist() {
        let dir = std::env::temp_dir();
        let err = locate_in(
            Some(Path::new("/nonexistent/libonnxruntime.so")),
            Some(dir.clone()),
            Some(dir.clone()),
        )
        .unwrap_err();
        assert!(
            matches!(&err, Error::ModelFile { path, reason, .. }
                if path == Path::new("/nonexistent/libonnxruntime.so") && reason.contains("pip download")),
            "{err}"
        );
    }

    #[test]
    fn the_environment_comes_before_the_fixtures() {
        let err = locate_in(None, Some(PathBuf::from("/nonexistent/env.so")), None).unwrap_err();
        assert!(
            matches!(&err, Error::ModelFile { path, .. } if path == Path::new("/nonexistent/env.so")),
            "{err}"
        );
    }

    #[test]
    fn nothing_found_says_where_it_looked_and_how_to_install() {
        let empty = std::env::temp_dir().join("ambres-ort-no-fixtures");
        let err = locate_in(None, None, Some(empty.clone())).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("ORT_DYLIB_PATH unset"), "{text}");
        assert!(text.contains(&empty.display().to_string()), "{text}");
        assert!(text.contains("onnxruntime==1.32.0"), "{text}");
        let err = locate_in(None, None, None).unwrap_err();
        assert!(err.to_string().contains("HOME unset"), "{err}");
    }

    #[test]
    fn zero_threads_is_a_config_error() {
        let err = SessionSettings::new()
            .with_threads(0)
            .open(Path::new("/nonexistent/graph.onnx"))
            .unwrap_err();
        assert!(matches!(err, Error::Config { .. }), "{err}");
    }

    #[test]
    fn the_fixture_copy_is_found() {
        let dir = std::env::temp_dir().join(format!("ambres-ort-fixture-{}", std::process::id()));
        let lib = dir.join("onnxruntime").join("libonnxruntime.so.1.32.0");
        std::fs::create_dir_all(lib.parent().unwrap()).unwrap();
        std::fs::write(&lib, b"not really").unwrap();
        assert_eq!(locate_in(None, None, Some(dir.clone())).unwrap(), lib);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
