//! Harness faults against the real binary and real SUMO (issue 7, point 4): SUMO killed in the middle of `run`
//! and of one `eval` job, the `eval` process itself killed (atomic files, resume to the same report), and
//! `--demand` scaling the departures. Each must end with a clear error within seconds, never a hang.
#![cfg(target_os = "linux")]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A fresh temporary directory, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("sim-harness-faults-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Starts `sim-harness args` from the repository root; stderr and stdout go to `log`.
fn spawn(args: &[&str], log: &Path) -> Child {
    let file = std::fs::File::create(log).unwrap();
    Command::new(env!("CARGO_BIN_EXE_sim-harness"))
        .args(args)
        .current_dir(root())
        .stdin(Stdio::null())
        .stdout(file.try_clone().unwrap())
        .stderr(file)
        .spawn()
        .expect("sim-harness starts")
}

/// Runs `sim-harness args` to the end (at most `limit`); returns the exit code and its output.
fn run_to_end(args: &[&str], log: &Path, limit: Duration) -> (i32, String) {
    let mut child = spawn(args, log);
    let code = wait(&mut child, limit);
    (code, std::fs::read_to_string(log).unwrap())
}

/// Waits for the child to exit, killing it (and failing) after `limit`.
fn wait(child: &mut Child, limit: Duration) -> i32 {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status.code().unwrap_or(-1);
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("sim-harness did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The live processes named `sumo` whose parent is `parent`, from /proc.
fn sumo_children(parent: u32) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else { return Vec::new() };
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else { continue };
        let Some((comm, state, ppid)) = proc_stat(pid) else { continue };
        if comm == "sumo" && ppid == parent && state != 'Z' {
            found.push(pid);
        }
    }
    found
}

/// `(comm, state, ppid)` of a process.
fn proc_stat(pid: u32) -> Option<(String, char, u32)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let open = stat.find('(')?;
    let close = stat.rfind(')')?;
    let comm = stat[open + 1..close].to_string();
    let mut rest = stat[close + 1..].split_whitespace();
    let state = rest.next()?.chars().next()?;
    let ppid = rest.next()?.parse().ok()?;
    Some((comm, state, ppid))
}

/// Whether `pid` holds an established TCP connection (SUMO has accepted the harness's TraCI client), from
/// its socket inodes in /proc/PID/fd and their states in /proc/net/tcp{,6}: killing SUMO before that tests
/// start-up, not a SUMO dying mid-run, and on a loaded machine start-up can take seconds.
fn connected(pid: u32) -> bool {
    let Ok(fds) = std::fs::read_dir(format!("/proc/{pid}/fd")) else { return false };
    let inodes: Vec<String> = fds
        .flatten()
        .filter_map(|fd| std::fs::read_link(fd.path()).ok())
        .filter_map(|target| {
            let t = target.to_string_lossy().into_owned();
            t.strip_prefix("socket:[").and_then(|r| r.strip_suffix(']')).map(str::to_string)
        })
        .collect();
    ["/proc/net/tcp", "/proc/net/tcp6"].iter().any(|table| {
        std::fs::read_to_string(table).is_ok_and(|text| {
            text.lines().skip(1).any(|line| {
                let cells: Vec<&str> = line.split_whitespace().collect();
                // `st` 01 is ESTABLISHED; the inode is the tenth column.
                cells.len() > 9 && cells[3] == "01" && inodes.iter().any(|i| i == cells[9])
            })
        })
    })
}

/// Waits until `check` gives a value, failing after `limit` with `what`.
fn wait_until<T>(limit: Duration, what: &str, mut check: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(v) = check() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn kill(pid: u32) {
    let status = Command::new("kill").args(["-KILL", &pid.to_string()]).status().unwrap();
    assert!(status.success(), "kill -KILL {pid}");
}

fn as_str(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: not complete JSON: {e}", path.display()))
}

/// The job files a reader looks at (`jobs/*.json`; temporary files are hidden, `.name.tmp-PID`).
fn job_files(out: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(out.join("jobs"))
        .map(|entries| {
            entries
                .flatten()
                .filter_map(|e| e.file_name().to_str().map(str::to_string))
                .filter(|n| !n.starts_with('.'))
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

#[test]
fn sumo_killed_mid_run_names_the_run_and_the_signal() {
    let dir = Scratch::new("run");
    let out = dir.0.join("run");
    let log = dir.0.join("run.log");
    let mut child = spawn(&["run", "--duration", "3600", "--omega", "0.25", "--out", out.to_str().unwrap()], &log);
    let sumo = wait_until(Duration::from_secs(60), "SUMO to start", || sumo_children(child.id()).first().copied());
    wait_until(Duration::from_secs(60), "SUMO to accept the connection", || connected(sumo).then_some(()));
    std::thread::sleep(Duration::from_millis(200));
    kill(sumo);
    let killed = Instant::now();
    let code = wait(&mut child, Duration::from_secs(20));
    let took = killed.elapsed();
    let text = std::fs::read_to_string(&log).unwrap();
    assert_eq!(code, 1, "{text}");
    assert!(took < Duration::from_secs(5), "exit took {took:?} after the kill: {text}");
    assert!(text.contains("run at ω 0.25") && text.contains("SUMO died"), "{text}");
    assert!(text.contains("SIGKILL") || text.contains("signal: 9"), "{text}");
    assert!(!text.contains("panicked"), "{text}");
    assert!(!out.join("run.json").exists(), "a run SUMO did not finish wrote run.json");
}

#[test]
fn sumo_killed_in_one_eval_job_keeps_the_others_for_the_rerun() {
    let dir = Scratch::new("eval-job");
    let out = dir.0.join("eval");
    let args =
        ["eval", "--omegas", "3", "--jobs", "1", "--duration", "200", "--seed", "5", "--out", out.to_str().unwrap()];
    let mut child = spawn(&args, &dir.0.join("first.log"));
    // Job 0's SUMO is closed before its file is written: a SUMO seen after that runs job 1.
    wait_until(Duration::from_secs(120), "the first job file", || {
        out.join("jobs/w000_e0000.json").is_file().then_some(())
    });
    let sumo = wait_until(Duration::from_secs(30), "job 1's SUMO", || sumo_children(child.id()).first().copied());
    wait_until(Duration::from_secs(60), "job 1's SUMO to accept the connection", || connected(sumo).then_some(()));
    std::thread::sleep(Duration::from_millis(200));
    kill(sumo);
    let code = wait(&mut child, Duration::from_secs(120));
    let text = std::fs::read_to_string(dir.0.join("first.log")).unwrap();
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("job w001_e0000 (ω 0.500, episode 0)") && text.contains("SUMO died"), "{text}");
    assert!(text.contains("SIGKILL") || text.contains("signal: 9"), "{text}");
    assert!(text.contains("1 of 3 jobs failed") && text.contains("reused on rerun"), "{text}");
    assert!(!text.contains("panicked"), "{text}");
    assert_eq!(job_files(&out), ["w000_e0000.json", "w002_e0000.json"], "{text}");
    assert!(!out.join("report.json").exists());

    let (code, text) = run_to_end(&args, &dir.0.join("second.log"), Duration::from_secs(120));
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("2 of 3 jobs reused"), "{text}");
    let report = read_json(&out.join("report.json"));
    assert_eq!((report["jobs_run"].as_u64(), report["jobs_reused"].as_u64()), (Some(1), Some(2)));
}

#[test]
fn a_killed_eval_leaves_complete_files_and_resumes_to_the_same_report() {
    let dir = Scratch::new("eval-kill");
    let whole = dir.0.join("whole");
    let resumed = dir.0.join("resumed");
    let args = |out: &Path| -> Vec<String> {
        ["eval", "--omegas", "3", "--jobs", "1", "--duration", "60", "--seed", "4", "--out", out.to_str().unwrap()]
            .map(String::from)
            .to_vec()
    };

    let (code, text) = run_to_end(&as_str(&args(&whole)), &dir.0.join("whole.log"), Duration::from_secs(180));
    assert_eq!(code, 0, "{text}");

    let mut child = spawn(&as_str(&args(&resumed)), &dir.0.join("killed.log"));
    wait_until(Duration::from_secs(120), "the first job file", || {
        resumed.join("jobs/w000_e0000.json").is_file().then_some(())
    });
    let sumo = wait_until(Duration::from_secs(30), "job 1's SUMO", || sumo_children(child.id()).first().copied());
    kill(child.id());
    let _ = child.wait();
    // The orphaned SUMO sees its connection close and ends by itself.
    wait_until(Duration::from_secs(15), "the orphaned SUMO to end", || {
        proc_stat(sumo).is_none_or(|(_, state, _)| state == 'Z').then_some(())
    });
    assert!(!resumed.join("report.json").exists(), "report.json written by a killed eval");
    let jobs = job_files(&resumed);
    assert!(!jobs.is_empty() && jobs.len() < 3, "{jobs:?}");
    for name in &jobs {
        let job = read_json(&resumed.join("jobs").join(name));
        assert!(job["key"]["omega"].is_number() && job["trips"].is_array(), "{name}: {job}");
    }

    let (code, text) = run_to_end(&as_str(&args(&resumed)), &dir.0.join("resume.log"), Duration::from_secs(180));
    assert_eq!(code, 0, "{text}");
    assert!(text.contains(&format!("{} of 3 jobs reused", jobs.len())), "{text}");
    let (a, b) = (read_json(&whole.join("report.json")), read_json(&resumed.join("report.json")));
    assert_eq!(b["jobs_reused"].as_u64(), Some(jobs.len() as u64));
    assert_eq!(a["records"], b["records"], "per-ω records differ after the resume");
    assert_eq!(a["fronts"], b["fronts"]);
    assert_eq!(
        std::fs::read_to_string(whole.join("per_omega.csv")).unwrap(),
        std::fs::read_to_string(resumed.join("per_omega.csv")).unwrap()
    );
}

#[test]
fn demand_scales_the_departures_and_is_recorded() {
    let dir = Scratch::new("demand");
    let mut departed = Vec::new();
    for demand in ["1200", "2400"] {
        let out = dir.0.join(demand);
        let (code, text) = run_to_end(
            &["run", "--duration", "300", "--seed", "2", "--demand", demand, "--out", out.to_str().unwrap()],
            &dir.0.join(format!("{demand}.log")),
            Duration::from_secs(240),
        );
        assert_eq!(code, 0, "{text}");
        let run = read_json(&out.join("run.json"));
        assert_eq!(run["demand_veh_h"].as_f64(), Some(demand.parse().unwrap()));
        departed.push(run["departed"].as_u64().unwrap() as f64);
    }
    // Poisson counts over 300 s: 100 and 200 expected (within about 3 standard deviations).
    let (low, high) = (departed[0], departed[1]);
    assert!((70.0..=130.0).contains(&low), "1200 veh/h: {low} departures in 300 s");
    assert!((158.0..=242.0).contains(&high), "2400 veh/h: {high} departures in 300 s");
    assert!(high > 1.5 * low, "2400 veh/h: {high} departures, 1200 veh/h: {low}");

    // eval records the demand in its configuration and in every job's identity.
    let out = dir.0.join("eval");
    let (code, text) = run_to_end(
        &["eval", "--omegas", "1", "--duration", "20", "--demand", "1800", "--out", out.to_str().unwrap()],
        &dir.0.join("eval.log"),
        Duration::from_secs(120),
    );
    assert_eq!(code, 0, "{text}");
    assert_eq!(read_json(&out.join("report.json"))["config"]["demand_veh_h"].as_f64(), Some(1800.0));
    assert_eq!(read_json(&out.join("jobs/w000_e0000.json"))["key"]["demand_veh_h"].as_f64(), Some(1800.0));
}
