//! Finding and starting `sumo`, and keeping the tail of its output.

use std::ffi::{OsStr, OsString};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::error::{Result, TraciError};

/// Options that [`crate::Sumo::launch`] adds itself; `--remote-port` must not be given by the caller, the
/// others are added only when the caller did not give them (SUMO rejects an option given twice).
pub const MANAGED_OPTIONS: [&str; 3] = ["--remote-port", "--num-clients", "--no-step-log"];

/// How to start SUMO.
#[derive(Clone, Debug)]
pub struct LaunchConfig {
    /// The binary; `None` looks it up with [`locate_sumo`].
    pub binary: Option<PathBuf>,
    /// Start `sumo-gui` instead of `sumo` (the caller adds `--start` / `--quit-on-end` if wanted).
    pub gui: bool,
    /// SUMO options: `-c cfg` or `-n net -r routes`, `--step-length`, `--seed`, … Not `--remote-port`.
    pub args: Vec<OsString>,
    /// The TraCI port; `None` (the default) picks a free one and retries on another if SUMO then finds it
    /// taken. A given port that is in use gives [`TraciError::Launch`] naming it.
    pub port: Option<u16>,
    /// Working directory of the process (relative paths in `args` resolve against it).
    pub working_dir: Option<PathBuf>,
    /// Also write everything SUMO prints (stdout and stderr) to this file.
    pub log_file: Option<PathBuf>,
    /// How long to keep trying to connect after the start.
    pub connect_timeout: Duration,
    /// Read and write timeout of the socket: a SUMO that does not answer within it gives
    /// [`TraciError::Timeout`].
    pub io_timeout: Duration,
}

impl Default for LaunchConfig {
    fn default() -> Self {
        LaunchConfig {
            binary: None,
            gui: false,
            args: Vec::new(),
            port: None,
            working_dir: None,
            log_file: None,
            connect_timeout: Duration::from_secs(10),
            io_timeout: Duration::from_secs(30),
        }
    }
}

impl LaunchConfig {
    /// No options, default timeouts (connect 10 s, I/O 30 s).
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one option or value.
    pub fn arg(mut self, arg: impl Into<OsString>) -> Self {
        self.args.push(arg.into());
        self
    }

    /// Adds options.
    pub fn args<I: IntoIterator<Item = S>, S: Into<OsString>>(mut self, args: I) -> Self {
        self.args.extend(args.into_iter().map(Into::into));
        self
    }

    /// `-c <file>`.
    pub fn config_file(self, path: impl AsRef<Path>) -> Self {
        self.arg("-c").arg(path.as_ref())
    }

    /// `-n <file>`.
    pub fn net_file(self, path: impl AsRef<Path>) -> Self {
        self.arg("-n").arg(path.as_ref())
    }

    /// `-r <file>` (several files separated by commas).
    pub fn route_files(self, path: impl AsRef<Path>) -> Self {
        self.arg("-r").arg(path.as_ref())
    }

    /// `--step-length <s>`.
    pub fn step_length(self, seconds: f64) -> Self {
        self.arg("--step-length").arg(format!("{seconds}"))
    }

    /// `--seed <n>`.
    pub fn seed(self, seed: u64) -> Self {
        self.arg("--seed").arg(seed.to_string())
    }

    /// Use `sumo-gui`.
    pub fn gui(mut self, gui: bool) -> Self {
        self.gui = gui;
        self
    }

    /// Use this binary instead of looking one up.
    pub fn binary(mut self, path: impl Into<PathBuf>) -> Self {
        self.binary = Some(path.into());
        self
    }

    /// Copy SUMO's output into this file.
    pub fn log_file(mut self, path: impl Into<PathBuf>) -> Self {
        self.log_file = Some(path.into());
        self
    }

    /// Use this TraCI port instead of picking a free one.
    pub fn port(mut self, port: u16) -> Self {
        self.port = Some(port);
        self
    }

    /// Run SUMO in this directory.
    pub fn working_dir(mut self, path: impl Into<PathBuf>) -> Self {
        self.working_dir = Some(path.into());
        self
    }

    /// How long to try to connect.
    pub fn connect_timeout(mut self, timeout: Duration) -> Self {
        self.connect_timeout = timeout;
        self
    }

    /// Socket read/write timeout.
    pub fn io_timeout(mut self, timeout: Duration) -> Self {
        self.io_timeout = timeout;
        self
    }

    /// The options SUMO is started with for `port`.
    pub fn command_line(&self, port: u16) -> Result<Vec<OsString>> {
        let has = |name: &str| self.args.iter().any(|a| a.to_str().is_some_and(|a| a == name));
        if has("--remote-port") {
            return Err(TraciError::Launch(
                "`--remote-port` is chosen by the client; leave it out of the options (set `LaunchConfig::port` to fix it)"
                    .into(),
            ));
        }
        let mut args = self.args.clone();
        args.extend(["--remote-port".into(), port.to_string().into()]);
        if !has("--num-clients") {
            args.extend(["--num-clients".into(), "1".into()]);
        }
        if !has("--no-step-log") {
            args.extend(["--no-step-log".into(), "true".into()]);
        }
        Ok(args)
    }
}

/// A binary to run and the `SUMO_HOME` to give it when the environment has none.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SumoBinary {
    /// The executable.
    pub program: PathBuf,
    /// `SUMO_HOME` derived from its location (the directory above `bin` that holds `data/xsd`).
    pub home: Option<PathBuf>,
}

/// File name of `sumo` or `sumo-gui` on this platform.
pub fn sumo_name(gui: bool) -> String {
    format!("{}{}", if gui { "sumo-gui" } else { "sumo" }, std::env::consts::EXE_SUFFIX)
}

/// How to install the SUMO release this crate speaks to (API version [`crate::API_VERSION`]) into a project's
/// virtual environment; [`TraciError::NotFound`] ends with it.
pub const INSTALL_HINT: &str = "install SUMO with `.venv/bin/pip install eclipse-sumo==1.28.0` or set SUMO_HOME";

/// Where SUMO's tools are looked for, in order: `$SUMO_HOME/bin`, then virtual environments
/// (`$VIRTUAL_ENV`, `.venv` in the current directory or one above it, the `.venv` beside this crate's
/// directory: the workspace's, when the crate is built inside one), then `PATH`. [`locate_sumo`] searches
/// these for `sumo`; the same order serves other SUMO tools (`netconvert`, …).
#[derive(Clone, Debug, Default)]
pub struct ToolSearch {
    /// `$SUMO_HOME`.
    pub sumo_home: Option<PathBuf>,
    /// Virtual environments, most specific first.
    pub venvs: Vec<PathBuf>,
    /// `$PATH`.
    pub path_var: Option<std::ffi::OsString>,
}

impl ToolSearch {
    /// The search of this process's environment.
    pub fn from_env() -> Self {
        let mut venvs: Vec<PathBuf> = Vec::new();
        if let Some(v) = std::env::var_os("VIRTUAL_ENV") {
            venvs.push(PathBuf::from(v));
        }
        if let Ok(cwd) = std::env::current_dir() {
            venvs.extend(cwd.ancestors().map(|d| d.join(".venv")));
        }
        if let Some(workspace) = Path::new(env!("CARGO_MANIFEST_DIR")).parent() {
            venvs.push(workspace.join(".venv"));
        }
        Self { sumo_home: std::env::var_os("SUMO_HOME").map(PathBuf::from), venvs, path_var: std::env::var_os("PATH") }
    }
}

/// Finds `sumo` (or `sumo-gui`) where [`ToolSearch`] looks: `$SUMO_HOME/bin`, then virtual environments
/// (`$VIRTUAL_ENV`, `.venv` in the current directory or above, the workspace's `.venv`), then `PATH`. In a virtual environment the real binary inside the
/// `eclipse-sumo` package (`lib/python*/site-packages/sumo/bin`) is preferred to the `bin/sumo` Python
/// wrapper, which runs SUMO as a grandchild that killing the wrapper would orphan; a wrapper found on
/// `PATH` is followed to its package the same way.
pub fn locate_sumo(gui: bool) -> Result<SumoBinary> {
    let search = ToolSearch::from_env();
    locate_sumo_in(gui, search.sumo_home.as_deref(), &search.venvs, search.path_var.as_deref())
}

/// [`locate_sumo`] with the environment given explicitly.
pub fn locate_sumo_in(
    gui: bool,
    sumo_home: Option<&Path>,
    venvs: &[PathBuf],
    path_var: Option<&OsStr>,
) -> Result<SumoBinary> {
    let name = sumo_name(gui);
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(home) = sumo_home {
        candidates.push(home.join("bin").join(&name));
    }
    for venv in venvs {
        candidates.extend(package_binaries(venv, &name));
        candidates.push(venv.join("bin").join(&name));
    }
    if let Some(path) = path_var {
        candidates.extend(std::env::split_paths(path).filter(|d| !d.as_os_str().is_empty()).map(|d| d.join(&name)));
    }
    let mut looked: Vec<PathBuf> = Vec::new();
    for candidate in candidates {
        if looked.contains(&candidate) {
            continue;
        }
        if candidate.is_file() {
            let program =
                if is_script(&candidate) { unwrap_script(&candidate, &name).unwrap_or(candidate) } else { candidate };
            let home = home_of(&program);
            return Ok(SumoBinary { program, home });
        }
        looked.push(candidate);
    }
    Err(TraciError::NotFound { name, looked })
}

/// `<venv>/lib/python*/site-packages/sumo/bin/<name>` for every Python version present.
fn package_binaries(venv: &Path, name: &str) -> Vec<PathBuf> {
    let mut found = Vec::new();
    for lib in ["lib", "lib64"] {
        let Ok(entries) = std::fs::read_dir(venv.join(lib)) else { continue };
        let mut dirs: Vec<PathBuf> = entries
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_str().is_some_and(|n| n.starts_with("python")))
            .map(|e| e.path().join("site-packages").join("sumo").join("bin").join(name))
            .filter(|p| p.is_file())
            .collect();
        dirs.sort();
        found.extend(dirs);
    }
    found
}

/// The packaged binary behind a pip wrapper script, found from the script's `#!` interpreter
/// (`<venv>/bin/python3` → `<venv>`).
fn unwrap_script(script: &Path, name: &str) -> Option<PathBuf> {
    let mut head = [0u8; 512];
    let n = std::fs::File::open(script).and_then(|mut f| f.read(&mut head)).ok()?;
    let text = std::str::from_utf8(&head[..n]).ok()?;
    let interpreter = text.lines().next()?.strip_prefix("#!")?.split_whitespace().next()?;
    let venv = Path::new(interpreter).parent()?.parent()?;
    package_binaries(venv, name).into_iter().next()
}

/// Whether the file starts with `#!`: the Python wrapper that pip installs into a virtual environment for each
/// of SUMO's tools (it sets `SUMO_HOME` itself), rather than the tool's binary.
pub fn is_script(path: &Path) -> bool {
    let mut magic = [0u8; 2];
    std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut magic)).is_ok() && &magic == b"#!"
}

/// `SUMO_HOME` for one of SUMO's binaries at `<home>/bin/<name>` (`sumo`, `netconvert`, …), if that directory
/// holds SUMO's schemas.
pub fn home_of(program: &Path) -> Option<PathBuf> {
    let home = program.parent()?.parent()?;
    home.join("data").join("xsd").is_dir().then(|| home.to_path_buf())
}

/// On Linux, has the kernel kill SUMO (SIGKILL) when the thread that started it ends, so that a client that
/// is itself killed leaves no SUMO behind: one waiting for its client in `accept()` would wait for ever.
/// (A SUMO is meant to be started, driven and closed on one thread.)
#[cfg(target_os = "linux")]
fn end_with_parent(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    unsafe extern "C" {
        fn prctl(option: i32, ...) -> i32;
        fn getppid() -> i32;
    }
    const PR_SET_PDEATHSIG: i32 = 1;
    const SIGKILL: u64 = 9;
    let parent = std::process::id() as i32;
    // SAFETY: between fork and exec only async-signal-safe calls are made (prctl, getppid) and nothing is
    // allocated; the closure only reads a copied integer.
    unsafe {
        command.pre_exec(move || {
            if prctl(PR_SET_PDEATHSIG, SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent may have died before the call: then nothing would deliver the signal (ESRCH, without
            // allocating).
            if getppid() != parent {
                return Err(std::io::Error::from_raw_os_error(3));
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn end_with_parent(_command: &mut Command) {}

/// The last bytes SUMO printed, shared with the threads that drain its pipes.
#[derive(Debug, Default)]
pub(crate) struct OutputLog {
    tail: Mutex<Vec<u8>>,
    /// Pipes that reached end of file.
    closed: AtomicUsize,
}

/// Bytes of output kept.
const TAIL_BYTES: usize = 32 * 1024;

impl OutputLog {
    fn append(&self, bytes: &[u8]) {
        let mut tail = self.tail.lock().unwrap_or_else(|e| e.into_inner());
        tail.extend_from_slice(bytes);
        if tail.len() > 2 * TAIL_BYTES {
            let cut = tail.len() - TAIL_BYTES;
            tail.drain(..cut);
        }
    }

    /// The last `max_lines` lines of output.
    pub(crate) fn tail(&self, max_lines: usize) -> String {
        let tail = self.tail.lock().unwrap_or_else(|e| e.into_inner());
        let text = String::from_utf8_lossy(&tail);
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(max_lines)..].join("\n")
    }
}

/// The SUMO child process.
#[derive(Debug)]
pub(crate) struct SumoProcess {
    child: Child,
    program: PathBuf,
    log: Arc<OutputLog>,
    drains: Vec<JoinHandle<()>>,
    status: Option<ExitStatus>,
}

impl SumoProcess {
    /// Starts the binary with `args`, draining stdout and stderr into the log (and the log file).
    pub(crate) fn spawn(binary: &SumoBinary, args: &[OsString], config: &LaunchConfig) -> Result<Self> {
        let mut command = Command::new(&binary.program);
        command.args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
        if std::env::var_os("SUMO_HOME").is_none()
            && let Some(home) = &binary.home
        {
            command.env("SUMO_HOME", home);
        }
        if let Some(dir) = &config.working_dir {
            command.current_dir(dir);
        }
        end_with_parent(&mut command);
        let file = match &config.log_file {
            Some(path) => Some(Arc::new(Mutex::new(
                std::fs::File::create(path)
                    .map_err(|e| TraciError::Launch(format!("cannot create the log file {}: {e}", path.display())))?,
            ))),
            None => None,
        };
        let mut child =
            command.spawn().map_err(|e| TraciError::Launch(format!("cannot run {}: {e}", binary.program.display())))?;
        let log = Arc::new(OutputLog::default());
        let mut drains = Vec::new();
        let pipes: [Option<Box<dyn Read + Send>>; 2] = [
            child.stdout.take().map(|p| Box::new(p) as Box<dyn Read + Send>),
            child.stderr.take().map(|p| Box::new(p) as Box<dyn Read + Send>),
        ];
        for mut pipe in pipes.into_iter().flatten() {
            let log = Arc::clone(&log);
            let file = file.clone();
            let spawned = std::thread::Builder::new().name("sumo-output".into()).spawn(move || {
                let mut buf = [0u8; 4096];
                loop {
                    match pipe.read(&mut buf) {
                        Ok(0) | Err(_) => break,
                        Ok(n) => {
                            log.append(&buf[..n]);
                            if let Some(f) = &file {
                                let _ = f.lock().unwrap_or_else(|e| e.into_inner()).write_all(&buf[..n]);
                            }
                        }
                    }
                }
                log.closed.fetch_add(1, Ordering::SeqCst);
            });
            match spawned {
                Ok(handle) => drains.push(handle),
                Err(e) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(TraciError::Launch(format!("cannot start the output thread: {e}")));
                }
            }
        }
        Ok(SumoProcess { child, program: binary.program.clone(), log, drains, status: None })
    }

    /// The process id.
    pub(crate) fn id(&self) -> u32 {
        self.child.id()
    }

    /// The exit status, if the process has ended.
    pub(crate) fn try_status(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().ok().flatten();
        }
        self.status
    }

    /// Waits up to `timeout` for the process to end.
    pub(crate) fn wait_for(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_status() {
                return Some(s);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Kills the process (SIGKILL on Unix) and reaps it.
    pub(crate) fn kill(&mut self) -> std::io::Result<()> {
        if self.try_status().is_some() {
            return Ok(());
        }
        self.child.kill()?;
        self.status = self.child.wait().ok();
        Ok(())
    }

    /// The last `max_lines` lines SUMO printed; after an exit, waits briefly for the pipes to drain.
    pub(crate) fn output_tail(&mut self, max_lines: usize) -> String {
        if self.try_status().is_some() {
            let deadline = Instant::now() + Duration::from_millis(500);
            while self.log.closed.load(Ordering::SeqCst) < self.drains.len() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        self.log.tail(max_lines)
    }

    /// What is known about the process, for error messages: its state and the tail of its output.
    pub(crate) fn describe(&mut self) -> String {
        let state = match self.try_status() {
            Some(s) => format!("{} (pid {}) exited: {s}", self.program.display(), self.id()),
            None => format!("{} (pid {}) is still running", self.program.display(), self.id()),
        };
        let tail = self.output_tail(20);
        if tail.trim().is_empty() {
            format!("{state}; it printed nothing")
        } else {
            format!("{state}; its output ended with:\n{tail}")
        }
    }
}

impl Drop for SumoProcess {
    fn drop(&mut self) {
        let _ = self.kill();
        // The pipes close with the process: let the threads copy the last output. Do not wait long on a
        // grandchild that might still hold them.
        let deadline = Instant::now() + Duration::from_millis(500);
        while self.log.closed.load(Ordering::SeqCst) < self.drains.len() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(2));
        }
        if self.log.closed.load(Ordering::SeqCst) >= self.drains.len() {
            for handle in self.drains.drain(..) {
                let _ = handle.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn managed_options_are_added_once() {
        let c = LaunchConfig::new().net_file("a.net.xml").step_length(0.1);
        let args = c.command_line(4242).unwrap();
        let s: Vec<&str> = args.iter().map(|a| a.to_str().unwrap()).collect();
        assert_eq!(
            s,
            [
                "-n",
                "a.net.xml",
                "--step-length",
                "0.1",
                "--remote-port",
                "4242",
                "--num-clients",
                "1",
                "--no-step-log",
                "true"
            ]
        );
        let c = LaunchConfig::new().args(["--no-step-log", "false", "--num-clients", "1"]);
        let args = c.command_line(1).unwrap();
        assert_eq!(args.iter().filter(|a| *a == "--no-step-log").count(), 1);
        assert_eq!(args.iter().filter(|a| *a == "--num-clients").count(), 1);
        assert!(matches!(LaunchConfig::new().args(["--remote-port", "1"]).command_line(2), Err(TraciError::Launch(_))));
    }

    #[test]
    fn not_found_lists_where_it_looked() {
        let err =
            locate_sumo_in(false, Some(Path::new("/nonexistent/home")), &[PathBuf::from("/nonexistent/venv")], None)
                .unwrap_err();
        let text = err.to_string();
        assert!(text.contains("/nonexistent/home/bin/sumo"), "{text}");
        assert!(text.contains("/nonexistent/venv/bin/sumo"), "{text}");
    }

    #[test]
    fn a_pip_wrapper_is_followed_to_the_packaged_binary() {
        let root = std::env::temp_dir().join(format!("sumo-traci-locate-{}", std::process::id()));
        let venv = root.join("venv");
        let package = venv.join("lib/python3.11/site-packages/sumo");
        std::fs::create_dir_all(venv.join("bin")).unwrap();
        std::fs::create_dir_all(package.join("bin")).unwrap();
        std::fs::create_dir_all(package.join("data/xsd")).unwrap();
        let wrapper = venv.join("bin").join(sumo_name(false));
        std::fs::write(&wrapper, format!("#!{}/bin/python3\nimport sys\n", venv.display())).unwrap();
        let real = package.join("bin").join(sumo_name(false));
        std::fs::write(&real, b"\x7fELF").unwrap();

        // Found through the virtual environment: the package binary comes before the wrapper.
        let found = locate_sumo_in(false, None, std::slice::from_ref(&venv), None).unwrap();
        assert_eq!(found, SumoBinary { program: real.clone(), home: Some(package.clone()) });
        // Found on PATH as the wrapper: followed through its interpreter.
        let path = std::env::join_paths([venv.join("bin")]).unwrap();
        let found = locate_sumo_in(false, None, &[], Some(&path)).unwrap();
        assert_eq!(found, SumoBinary { program: real, home: Some(package) });
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn output_tail_keeps_the_last_lines() {
        let log = OutputLog::default();
        for i in 0..10_000 {
            log.append(format!("line {i}\n").as_bytes());
        }
        assert_eq!(log.tail(2), "line 9998\nline 9999");
    }
}
