//! Helpers for the end-to-end tests: find the built `pwfcd` next to the test
//! executable (cargo builds every workspace binary before it runs tests).
//! Also the test support the crates share: the counting global allocator
//! (`alloc_count`) and the damage of files for property tests (`damage`).
//!
//! What it must never do: be linked into a binary that ships.

pub mod alloc_count;
pub mod damage;

/// The settings the service tests run with: a cheaper simulator and a filter
/// worker that trains on short windows (l = 3000), so that several rebuilds
/// fit in a test. Filters that short do not beat the pure delay on this
/// atmosphere (docs/operations.md, "The filter worker"), so they are accepted up to 3× the
/// delay's error and mixed in at m = 0.3: the tests exercise the machinery,
/// not the optics.
pub const SHORT_TRAINING: &[&str] = &[
    "sim.samples_per_subaperture=4",
    "predictor.training_frames=3000",
    "predictor.validation_frames=1000",
    "predictor.history=2",
    "predictor.alpha_relative=0.1",
    "predictor.max_validation_score=3",
    "predictor.allow_worse_than_delay=true",
    "predictor.mix=0.3",
    // Filters this poor (up to 3× the delay's error, n = 2) are often worse
    // than the integrator, and the loop-health supervisor would take them
    // out of service; tests of the supervisor turn it back on.
    "supervisor.enabled=false",
];

/// `pwfcd record`'s numpy rows, as a test reads them back.
pub mod rows {
    use std::path::Path;

    /// pol.npy and residual.npy.
    #[derive(npyz::Deserialize, Clone, Copy)]
    pub struct PolRow {
        pub frame_counter: u64,
        pub timestamp_ns: u64,
        pub filter_id: u64,
        pub mode: u32,
        pub mix: f32,
        pub values_nm: [f32; 349],
    }

    /// commands.npy (the geometry-wide field last, as in every row).
    #[derive(npyz::Deserialize, Clone, Copy)]
    pub struct CommandRow {
        pub frame_counter: u64,
        pub timestamp_ns: u64,
        pub tip_tilt_nm_per_m: [f32; 2],
        pub actuators_nm: [f32; 349],
    }

    /// metrics.npy.
    #[derive(npyz::Deserialize, Clone, Copy)]
    pub struct MetricsRow {
        pub frame_counter: u64,
        pub timestamp_ns: u64,
        pub filter_id: u64,
        pub mode: u32,
        pub mix: f32,
        pub residual_rms_nm: f32,
        pub clipped_actuators: u32,
        pub dark_subapertures: u32,
        pub compute_latency_ns: u64,
        pub wake_delay_ns: u64,
        pub deadline_missed: u32,
        pub has_truth: u32,
        pub true_residual_rms_nm: f32,
        pub true_residual_rms_no_tt_nm: f32,
        pub open_loop_rms_nm: f32,
        pub open_loop_rms_no_tt_nm: f32,
        pub strehl_k: f32,
        pub frames_lost_before: u64,
        pub compute_cpu_ns: u64,
        pub settings_generation: u64,
        pub loop_gain: f32,
        pub loop_leak: f32,
        pub wfs_noise_nm: f32,
    }

    /// Every row of an .npy file.
    pub fn read<T: npyz::Deserialize>(path: &Path) -> Vec<T> {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        npyz::NpyFile::new(&bytes[..])
            .unwrap()
            .into_vec::<T>()
            .unwrap()
    }
}

use std::path::PathBuf;
use std::process::Command;

pub fn pwfcd_path() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target directory");
    let bin = dir.join("pwfcd");
    assert!(
        bin.exists(),
        "{} not found: build it first with `cargo build --release -p pwfcd` (or run `cargo test --workspace`)",
        bin.display()
    );
    bin
}

/// The built `pwfcctl`, beside `pwfcd`.
pub fn pwfcctl_path() -> PathBuf {
    pwfcd_path().with_file_name("pwfcctl")
}

pub fn pwfcd() -> Command {
    let mut c = Command::new(pwfcd_path());
    c.env_remove("RUST_LOG");
    c
}

/// A pwfcd process started by a test, its stderr collected; killed if the
/// test panics before stopping it.
pub struct Process {
    child: Option<std::process::Child>,
    /// Collects stderr into `log_now`; ends when the process closes it.
    reader: Option<std::thread::JoinHandle<()>>,
    log_now: std::sync::Arc<std::sync::Mutex<String>>,
}

impl Process {
    /// Start `pwfcd ARGS`.
    pub fn start<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Process {
        Self::start_with_env(args, &[])
    }

    /// Start `pwfcd ARGS` with these environment variables set.
    pub fn start_with_env<S: AsRef<std::ffi::OsStr>>(args: &[S], env: &[(&str, &str)]) -> Process {
        Self::spawn(pwfcd().args(args).envs(env.iter().copied()))
    }

    /// Start `pwfcd ARGS` in directory `dir`.
    pub fn start_in<S: AsRef<std::ffi::OsStr>>(args: &[S], dir: &std::path::Path) -> Process {
        Self::spawn(pwfcd().args(args).current_dir(dir))
    }

    /// Start `pwfcd ARGS` in the network namespace `netns` (through `ip
    /// netns exec`, which becomes pwfcd: the pid and the signals are its),
    /// or here when None.
    pub fn start_in_netns<S: AsRef<std::ffi::OsStr>>(netns: Option<&str>, args: &[S]) -> Process {
        match netns {
            None => Self::start(args),
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(pwfcd_path()).args(args);
                c.env_remove("RUST_LOG");
                Self::spawn(&mut c)
            }
        }
    }

    fn spawn(command: &mut Command) -> Process {
        let mut child = command
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("pwfcd starts");
        let stderr = child.stderr.take().unwrap();
        let log_now = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let sink = log_now.clone();
        let reader = std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                let mut s = sink.lock().unwrap();
                s.push_str(&line);
                s.push('\n');
            }
        });
        Process {
            child: Some(child),
            reader: Some(reader),
            log_now,
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    /// What it has written to stderr so far.
    pub fn log_so_far(&self) -> String {
        self.log_now.lock().unwrap().clone()
    }

    /// Wait until its log contains `text`; panics after `timeout` with the log.
    pub fn wait_for_log(&mut self, text: &str, timeout: std::time::Duration) {
        let t0 = std::time::Instant::now();
        loop {
            if self.log_so_far().contains(text) {
                return;
            }
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                panic!(
                    "pwfcd exited ({status}) before logging {text:?}:\n{}",
                    self.log_so_far()
                );
            }
            assert!(
                t0.elapsed() < timeout,
                "no {text:?} in the log after {timeout:?}:\n{}",
                self.log_so_far()
            );
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    /// Its exit status, if it has exited (without waiting).
    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child
            .as_mut()
            .and_then(|c| c.try_wait().ok().flatten())
    }

    pub fn signal(&self, signal: i32) {
        // SAFETY: kill has no memory effects; the pid is our child's.
        unsafe { libc::kill(self.pid(), signal) };
    }

    /// Wait for it to exit by itself (up to `timeout`); returns (exit code, log).
    pub fn wait(mut self, timeout: std::time::Duration) -> (Option<i32>, String) {
        let t0 = std::time::Instant::now();
        let mut child = self.child.take().unwrap();
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if t0.elapsed() > timeout {
                let _ = child.kill();
                let _ = self.reader.take().unwrap().join();
                panic!(
                    "pwfcd did not exit within {timeout:?}:\n{}",
                    self.log_so_far()
                );
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        };
        let _ = self.reader.take().unwrap().join();
        (status.code(), self.log_so_far())
    }

    /// SIGINT, then wait; returns (exit code, log).
    pub fn stop(self) -> (Option<i32>, String) {
        self.signal(libc::SIGINT);
        self.wait(std::time::Duration::from_secs(30))
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A service prefix no other test (or daemon) uses.
pub fn unique_prefix(test: &str) -> String {
    format!("t{}-{test}", std::process::id())
}
