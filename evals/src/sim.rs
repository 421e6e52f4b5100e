//! The simulator subprocess: evals/sim/server.py under the project's virtualenv, spoken to over
//! stdin/stdout ([`crate::protocol`]). Every request waits for its reply with a timeout; a
//! simulator that exits or stops answering is an error carrying the end of its stderr, never a hang.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::{Receiver, RecvTimeoutError, bounded};
use serde_json::{Value, json};

use crate::EvalError;
use crate::protocol::{Data, Message, read_frame, write_frame};

/// The server program, carried inside the binary so the two always match.
const SERVER: &str = include_str!("../sim/server.py");
/// Lines of the simulator's stderr kept for error reports.
const STDERR_LINES: usize = 40;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    TransferCube,
    Insertion,
}

impl Task {
    pub fn parse(s: &str) -> Result<Self, EvalError> {
        match s {
            "transfer_cube" => Ok(Task::TransferCube),
            "insertion" => Ok(Task::Insertion),
            other => Err(EvalError::Invalid(format!(
                "task `{other}`: expected transfer_cube or insertion"
            ))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Task::TransferCube => "transfer_cube",
            Task::Insertion => "insertion",
        }
    }
    /// The task string written into datasets (LeRobot's `task` column).
    pub fn instruction(self) -> &'static str {
        match self {
            Task::TransferCube => {
                "Pick up the cube with the right arm and transfer it to the left arm."
            }
            Task::Insertion => "Insert the peg into the socket.",
        }
    }
    /// `observation.environment_state`: the cube pose, or the peg and socket poses.
    pub fn env_state_dim(self) -> usize {
        match self {
            Task::TransferCube => 7,
            Task::Insertion => 14,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Quality {
    /// gym-aloha's render settings.
    #[default]
    Stock,
    /// Shadow maps at 1024 and no multisampling (REFERENCE: mean abs pixel difference 0.5, 3x faster).
    Fast,
    /// No shadows, no multisampling.
    Fastest,
}

impl Quality {
    pub fn name(self) -> &'static str {
        match self {
            Quality::Stock => "stock",
            Quality::Fast => "fast",
            Quality::Fastest => "fastest",
        }
    }
}

/// Joint-position control (the 14-D action policies output) or end-effector control through the
/// mocap bodies (16-D: xyz, quaternion wxyz, gripper per arm), for scripted demonstrations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Joint,
    EndEffector,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Reset {
    pub task: Task,
    pub seed: u64,
    pub mode: Mode,
    /// Cameras to render after every step (`top`, `angle`, `front_close`, ...), at `size`.
    pub cameras: Vec<String>,
    pub size: (usize, usize),
    pub quality: Quality,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub height: usize,
    pub width: usize,
    pub rgb: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Obs {
    /// 6 joints + normalized gripper (0 closed, 1 open), per arm.
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub env_state: Vec<f64>,
    /// End-effector mode: the mocap poses (xyz + quat) and the gripper controls.
    pub mocap_left: Option<Vec<f64>>,
    pub mocap_right: Option<Vec<f64>>,
    pub gripper_ctrl: Option<Vec<f64>>,
    pub reward: f64,
    pub images: BTreeMap<String, Image>,
}

#[derive(Debug, Clone)]
pub struct SimConfig {
    pub python: PathBuf,
    /// For a reply to a step or reset.
    pub timeout: Duration,
    /// For the first reply (Python, MuJoCo and EGL start up).
    pub startup_timeout: Duration,
}

impl SimConfig {
    /// The simulator's Python, looked for as an installed tool would: `ACT_SIM_PYTHON`; a
    /// `sim-venv/` beside the binary; the user's data directory
    /// (`$XDG_DATA_HOME/act-rs/sim-venv`, by default `~/.local/share/act-rs/sim-venv`); then
    /// evals/sim/.venv of the source tree the binary was built from. `evals/setup-sim.sh`
    /// creates it (`ACT_SIM_VENV=DIR` puts it elsewhere).
    pub fn discover() -> Result<Self, EvalError> {
        let candidates = Self::candidates();
        let python = candidates.iter().find(|p| p.exists()).cloned().ok_or_else(|| {
            let tried: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
            EvalError::Invalid(format!(
                "no simulator Python (looked at {}). Install it with `bash evals/setup-sim.sh` in an act-rs checkout, \
                 or `ACT_SIM_VENV=~/.local/share/act-rs/sim-venv bash evals/setup-sim.sh` for a location that outlives the checkout, \
                 or point ACT_SIM_PYTHON at a Python with gym-aloha 0.1.5, mujoco 3.8.1 and dm-control 1.0.41",
                tried.join(", ")
            ))
        })?;
        Ok(Self {
            python,
            timeout: Duration::from_secs(60),
            startup_timeout: Duration::from_secs(180),
        })
    }

    fn candidates() -> Vec<PathBuf> {
        if let Some(p) = std::env::var_os("ACT_SIM_PYTHON") {
            return vec![PathBuf::from(p)];
        }
        let venv_python = |dir: PathBuf| dir.join("bin/python");
        let mut c = Vec::new();
        if let Some(dir) = std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(Path::to_path_buf))
        {
            c.push(venv_python(dir.join("sim-venv")));
        }
        let data = std::env::var_os("XDG_DATA_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/share")));
        if let Some(d) = data {
            c.push(venv_python(d.join("act-rs/sim-venv")));
        }
        c.push(venv_python(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("sim/.venv"),
        ));
        c
    }
}

fn server_path() -> Result<PathBuf, EvalError> {
    // One copy per server version, written atomically.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in SERVER.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    server_path_in(&std::env::temp_dir().join("act-rs-sim"), h)
}

fn server_path_in(dir: &Path, h: u64) -> Result<PathBuf, EvalError> {
    std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    let path = dir.join(format!("server-{h:016x}.py"));
    if !path.exists() {
        // A temp name of its own per call: simulators started at once from two threads of one
        // process both find no copy, and a shared temp name was renamed away under the second.
        static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = dir.join(format!(".server-{h:016x}.{}.{n}.tmp", std::process::id()));
        std::fs::write(&tmp, SERVER).map_err(|e| EvalError::io(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| EvalError::io(&path, e))?;
    }
    Ok(path)
}

pub struct Sim {
    child: Child,
    stdin: Option<ChildStdin>,
    replies: Receiver<Result<Option<Message>, EvalError>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    config: SimConfig,
    answered: bool,
}

impl Sim {
    pub fn start(config: SimConfig) -> Result<Self, EvalError> {
        let script = server_path()?;
        let mut cmd = Command::new(&config.python);
        cmd.arg(&script)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .env("PYTHONUNBUFFERED", "1");
        if std::env::var_os("MUJOCO_GL").is_none() {
            cmd.env("MUJOCO_GL", "egl");
        }
        let mut child = cmd.spawn().map_err(|e| {
            EvalError::Sim(format!(
                "cannot start {} {}: {e}",
                config.python.display(),
                script.display()
            ))
        })?;
        let stdin = child.stdin.take();
        let mut stdout = child
            .stdout
            .take()
            .ok_or_else(|| EvalError::Sim("no stdout".into()))?;
        let stderr_pipe = child
            .stderr
            .take()
            .ok_or_else(|| EvalError::Sim("no stderr".into()))?;
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        {
            let keep = stderr.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stderr_pipe).lines().map_while(Result::ok) {
                    let mut k = keep.lock().unwrap_or_else(|p| p.into_inner());
                    if k.len() == STDERR_LINES {
                        k.pop_front();
                    }
                    k.push_back(line);
                }
            });
        }
        let (tx, replies) = bounded(1);
        std::thread::spawn(move || {
            loop {
                let m = read_frame(&mut stdout);
                let end = !matches!(m, Ok(Some(_)));
                if tx.send(m).is_err() || end {
                    return;
                }
            }
        });
        Ok(Self {
            child,
            stdin,
            replies,
            stderr,
            config,
            answered: false,
        })
    }

    fn stderr_tail(&self) -> String {
        // Give the stderr thread a moment to catch the last lines of a dying process.
        std::thread::sleep(Duration::from_millis(100));
        let k = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        if k.is_empty() {
            "(no stderr)".into()
        } else {
            k.iter().cloned().collect::<Vec<_>>().join("\n")
        }
    }

    fn died(&mut self, what: &str) -> EvalError {
        let _ = self.child.kill();
        let status = self
            .child
            .wait()
            .map(|s| s.to_string())
            .unwrap_or_else(|e| e.to_string());
        EvalError::Sim(format!(
            "the simulator {what} ({status}); its stderr ends:\n{}",
            self.stderr_tail()
        ))
    }

    fn request(&mut self, header: Value, tensors: &[(&str, &[f64])]) -> Result<Message, EvalError> {
        let cmd = header.get("cmd").cloned().unwrap_or(Value::Null);
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(EvalError::Sim("the simulator is closed".into()));
        };
        if let Err(e) = write_frame(stdin, &header, tensors) {
            return Err(self.died(&format!("stopped reading requests ({e})")));
        }
        let wait = if self.answered {
            self.config.timeout
        } else {
            self.config.startup_timeout
        };
        match self.replies.recv_timeout(wait) {
            Ok(Ok(Some(m))) => {
                self.answered = true;
                if m.header.get("ok").and_then(Value::as_bool) == Some(true) {
                    Ok(m)
                } else {
                    let e = m.header.get("error").and_then(Value::as_str).unwrap_or("?");
                    Err(EvalError::Sim(format!(
                        "{cmd} failed in the simulator: {e}"
                    )))
                }
            }
            Ok(Ok(None)) | Err(RecvTimeoutError::Disconnected) => {
                Err(self.died(&format!("exited while answering {cmd}")))
            }
            Ok(Err(e)) => Err(self.died(&format!("sent a bad reply to {cmd}: {e}"))),
            Err(RecvTimeoutError::Timeout) => Err(self.died(&format!(
                "did not answer {cmd} within {} s and was killed",
                wait.as_secs()
            ))),
        }
    }

    pub fn reset(&mut self, r: &Reset) -> Result<Obs, EvalError> {
        let h = json!({
            "cmd": "reset",
            "task": r.task.name(),
            "seed": r.seed,
            "mode": match r.mode { Mode::Joint => "joint", Mode::EndEffector => "ee" },
            "cameras": r.cameras,
            "height": r.size.0,
            "width": r.size.1,
            "quality": r.quality.name(),
        });
        obs(self.request(h, &[])?)
    }

    pub fn step(&mut self, action: &[f64]) -> Result<Obs, EvalError> {
        obs(self.request(json!({"cmd": "step"}), &[("action", action)])?)
    }

    /// Renders the current state without stepping (e.g. a video camera the policy does not use).
    pub fn render(
        &mut self,
        cameras: &[String],
        size: (usize, usize),
    ) -> Result<BTreeMap<String, Image>, EvalError> {
        let m = self.request(
            json!({"cmd": "render", "cameras": cameras, "height": size.0, "width": size.1}),
            &[],
        )?;
        Ok(obs(m)?.images)
    }

    /// Asks the simulator to exit and waits for it.
    pub fn close(mut self) -> Result<(), EvalError> {
        self.request(json!({"cmd": "close"}), &[])?;
        self.stdin = None;
        let _ = self.child.wait();
        Ok(())
    }

    /// The process id (tests kill it).
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        // Closing stdin ends the server's loop; kill it if it lingers.
        self.stdin = None;
        for _ in 0..20 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn obs(m: Message) -> Result<Obs, EvalError> {
    let mut t = m.tensors;
    let mut f64s = |k: &str| -> Option<Vec<f64>> {
        match t.remove(k).map(|x| x.data) {
            Some(Data::F64(v)) => Some(v),
            _ => None,
        }
    };
    let qpos = f64s("qpos").unwrap_or_default();
    let qvel = f64s("qvel").unwrap_or_default();
    let env_state = f64s("env_state").unwrap_or_default();
    let (mocap_left, mocap_right, gripper_ctrl) = (
        f64s("mocap_left"),
        f64s("mocap_right"),
        f64s("gripper_ctrl"),
    );
    let mut images = BTreeMap::new();
    for (k, v) in t {
        if let (Some(cam), Data::U8(rgb)) = (k.strip_prefix("image."), v.data) {
            if v.shape.len() != 3
                || v.shape[2] != 3
                || rgb.len() != v.shape.iter().product::<usize>()
            {
                return Err(EvalError::Protocol(format!(
                    "image `{cam}` has shape {:?}",
                    v.shape
                )));
            }
            images.insert(
                cam.to_string(),
                Image {
                    height: v.shape[0],
                    width: v.shape[1],
                    rgb,
                },
            );
        }
    }
    Ok(Obs {
        qpos,
        qvel,
        env_state,
        mocap_left,
        mocap_right,
        gripper_ctrl,
        reward: m
            .header
            .get("reward")
            .and_then(Value::as_f64)
            .unwrap_or(0.0),
        images,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tests start simulators from several threads of one process at once; each must get the
    /// server's script (a shared temp name failed the later ones with "not found").
    #[test]
    fn threads_starting_at_once_all_get_the_script() {
        let dir = tempfile::tempdir().unwrap();
        let start = std::sync::Barrier::new(16);
        std::thread::scope(|s| {
            let calls: Vec<_> = (0..16)
                .map(|_| {
                    s.spawn(|| {
                        start.wait();
                        server_path_in(dir.path(), 7)
                    })
                })
                .collect();
            for c in calls {
                let path = c.join().unwrap().unwrap();
                assert_eq!(std::fs::read_to_string(path).unwrap(), SERVER);
            }
        });
    }
}
