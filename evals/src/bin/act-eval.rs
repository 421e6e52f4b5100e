//! act-eval: records scripted ALOHA demonstrations and evaluates policies in MuJoCo.

use std::path::PathBuf;

use act_eval::record::{RecordConfig, record_parallel};
use act_eval::rollout::{RolloutConfig, execution, rollout};
use act_eval::sim::{Quality, Sim, SimConfig, Task};
use act_infer::Controller;
use act_infer::Policy;
use act_infer::protocol::ServeMode;
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "act-eval",
    version,
    about = "MuJoCo ALOHA (gym-aloha) from Rust: scripted demonstrations into LeRobot datasets, policy rollouts.",
    long_about = "MuJoCo ALOHA (gym-aloha 0.1.5) in a Python subprocess, driven from Rust.\n\n\
        The simulator lives in evals/sim/.venv (bash evals/setup-sim.sh), or wherever ACT_SIM_PYTHON \
        points. Rendering is headless (MUJOCO_GL=egl).\n\n\
        Examples:\n  act-eval record --task transfer_cube --episodes 50 --seed 0 --out data/transfer_cube\n  \
        act-eval record --task insertion --episodes 50 --cameras top --size 96x128 --out data/insertion_96x128\n  \
        act-eval rollout --checkpoint outputs/run/checkpoints/last --task transfer_cube --episodes 50 --seed 1000 --videos 3\n  \
        act-eval curve --points out/vision-job/curve.jsonl --out out/vision-job/curve.png"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum TaskArg {
    #[value(name = "transfer_cube")]
    TransferCube,
    Insertion,
}

impl From<TaskArg> for Task {
    fn from(t: TaskArg) -> Self {
        match t {
            TaskArg::TransferCube => Task::TransferCube,
            TaskArg::Insertion => Task::Insertion,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum QualityArg {
    /// gym-aloha's settings.
    Stock,
    /// 1024 shadow maps, no multisampling (about 3x cheaper, mean pixel difference 0.5).
    Fast,
    /// No shadows, no multisampling.
    Fastest,
}

impl From<QualityArg> for Quality {
    fn from(q: QualityArg) -> Self {
        match q {
            QualityArg::Stock => Quality::Stock,
            QualityArg::Fast => Quality::Fast,
            QualityArg::Fastest => Quality::Fastest,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceArg {
    Cpu,
    Wgpu,
}

#[derive(Subcommand)]
enum Command {
    /// Scripted demonstrations (end-effector waypoints, replayed as joint actions) into a LeRobot v3.0 dataset.
    Record {
        #[arg(long, value_enum)]
        task: TaskArg,
        /// Successful episodes to keep.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// First seed; attempt k uses seed + k.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The dataset directory to create.
        #[arg(long)]
        out: PathBuf,
        /// Cameras to record (comma-separated: top, angle, front_close, left_wrist, right_wrist); none by default.
        #[arg(long, value_delimiter = ',')]
        cameras: Vec<String>,
        /// Camera size HxW.
        #[arg(long, default_value = "480x640", value_parser = act_infer::parse_size)]
        size: (usize, usize),
        #[arg(long, value_enum, default_value = "stock")]
        quality: QualityArg,
        /// Keep failed demonstrations too.
        #[arg(long)]
        keep_failed: bool,
        /// Give up after this many attempts (default: twice --episodes).
        #[arg(long)]
        max_attempts: Option<usize>,
        /// Simulator processes recording in parallel (rendering is CPU-bound: up to one per
        /// core). The dataset is the same as with one: episodes are written in seed order.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// The last line printed is {"attempted", "succeeded", "kept", "dataset"}.
        #[arg(long)]
        json: bool,
    },
    /// Runs a policy for seeded episodes and reports success and stage rates.
    Rollout {
        /// A checkpoint directory (act-train's, or LeRobot's save_pretrained layout).
        #[arg(long, required_unless_present = "server", conflicts_with = "server")]
        checkpoint: Option<PathBuf>,
        /// Run the policy behind `act-infer serve` at this URL (ws://HOST:PORT), as a robot
        /// would. Against a chunk-mode server --ensemble / --n-action-steps apply here; a
        /// step-mode server runs its own.
        #[arg(long)]
        server: Option<String>,
        /// The server's API key.
        #[arg(long, env = "ACT_INFER_API_KEY", requires = "server")]
        api_key: Option<String>,
        #[arg(long, value_enum)]
        task: TaskArg,
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        /// Temporal ensembling coefficient (e.g. 0.01); the action queue when absent.
        #[arg(long)]
        ensemble: Option<f64>,
        /// With the action queue: actions executed from each chunk before predicting again
        /// (default: the checkpoint's n_action_steps).
        #[arg(long, conflicts_with = "ensemble")]
        n_action_steps: Option<usize>,
        /// The ACT guide's loop: a new chunk every N steps, blended with the stored ones.
        #[arg(long, conflicts_with_all = ["ensemble", "n_action_steps"])]
        query_freq: Option<usize>,
        /// The blend's temperature: weights exp(-age / temperature), the newest chunk weighted most.
        #[arg(long, default_value_t = 10.0, requires = "query_freq")]
        temperature: f64,
        /// Videos of the first K episodes.
        #[arg(long, default_value_t = 0)]
        videos: usize,
        #[arg(long, default_value = "240x320", value_parser = act_infer::parse_size)]
        video_size: (usize, usize),
        #[arg(long, default_value_t = 400)]
        max_steps: usize,
        #[arg(long, value_enum, default_value = "stock")]
        quality: QualityArg,
        /// Report folder: eval.json, summary.png, videos/.
        #[arg(long, default_value = "out/eval")]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "cpu")]
        device: DeviceArg,
        /// The last line printed is {"success_rate", "success_ci95", "stage_rates",
        /// "stage_ci95", "chunk_boundary_ratio", "mean_return", "episodes"}.
        #[arg(long)]
        json: bool,
    },
    /// Plots success rate against training wall-clock minutes beside the published figures, from
    /// a JSON-lines file of evaluations (one {"step", "train_minutes", "success_rate",
    /// "episodes", "seed", "label"} per line; scripts/vision-job.sh writes one).
    Curve {
        /// The evaluations, JSON lines.
        #[arg(long)]
        points: PathBuf,
        /// The task whose published figures are drawn.
        #[arg(long, value_enum, default_value = "transfer_cube")]
        task: TaskArg,
        #[arg(long, default_value = "success against training time")]
        title: String,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
    },
}

fn device(d: DeviceArg) -> Result<Device> {
    Ok(act_model::runtime::device(match d {
        DeviceArg::Cpu => "cpu",
        DeviceArg::Wgpu => "wgpu",
    })?)
}

/// Errors are printed with each cause once (our errors already show their source).
fn main() -> std::process::ExitCode {
    act_data::error::exit_code(cli_main())
}

fn cli_main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Record {
            task,
            episodes,
            seed,
            out,
            cameras,
            size,
            quality,
            keep_failed,
            max_attempts,
            jobs,
            json,
        } => {
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let cfg = RecordConfig {
                task: task.into(),
                episodes,
                seed,
                max_attempts: max_attempts.unwrap_or(2 * episodes),
                keep_failed,
                cameras,
                size,
                quality: quality.into(),
                out,
            };
            if jobs == 0 {
                anyhow::bail!("--jobs must be at least 1");
            }
            let sim_cfg = SimConfig::discover()?;
            let mut sims = (0..jobs)
                .map(|_| Sim::start(sim_cfg.clone()))
                .collect::<Result<Vec<_>, _>>()?;
            let bar = act_data::progress::bar(episodes as u64, "episodes", "recording");
            let r =
                record_parallel(&mut sims, &cfg, Some(&bar)).context("recording demonstrations")?;
            bar.finish_and_clear();
            for sim in sims {
                sim.close()?;
            }
            println!(
                "{}: {} of {} scripted demonstrations succeeded ({} failed), {} kept in {}",
                cfg.task.name(),
                r.succeeded,
                r.attempted,
                r.attempted - r.succeeded,
                r.kept,
                r.dataset.display()
            );
            if json {
                println!(
                    "{}",
                    serde_json::json!({"attempted": r.attempted, "succeeded": r.succeeded, "kept": r.kept, "dataset": r.dataset})
                );
            }
            Ok(())
        }
        Command::Rollout {
            checkpoint,
            server,
            api_key,
            task,
            episodes,
            seed,
            ensemble,
            n_action_steps,
            query_freq,
            temperature,
            videos,
            video_size,
            max_steps,
            quality,
            out,
            device: d,
            json,
        } => {
            let cfg = RolloutConfig {
                task: task.into(),
                episodes,
                seed,
                ensemble,
                n_action_steps,
                blend: query_freq.map(|q| (q, temperature)),
                max_steps,
                videos,
                video_camera: "top".into(),
                video_size,
                quality: quality.into(),
                out,
            };
            let mut policy: Box<dyn Controller> = match (&checkpoint, &server) {
                (_, Some(url)) => {
                    let mut remote = act_infer::remote::connect(url, api_key.as_deref())?;
                    if remote.metadata().mode == ServeMode::Chunk {
                        let m = remote.metadata();
                        let e = execution(&cfg, m.n_action_steps);
                        e.check(m.chunk_size)?;
                        remote.set_execution(e)?;
                    } else if ensemble.is_some() || n_action_steps.is_some() || query_freq.is_some()
                    {
                        bail!(
                            "{url} serves step mode ({}): --ensemble, --n-action-steps and --query-freq apply to a chunk-mode server",
                            remote.execution().describe()
                        );
                    }
                    Box::new(remote)
                }
                (Some(ckpt), None) => {
                    let mut p = Policy::load(ckpt, &device(d)?)
                        .with_context(|| format!("loading {}", ckpt.display()))?;
                    if let Some(n) = n_action_steps {
                        p.set_n_action_steps(n)?;
                    }
                    let e = execution(&cfg, p.config.n_action_steps);
                    e.check(p.config.chunk_size)?;
                    p.set_execution(e);
                    Box::new(p)
                }
                (None, None) => bail!("give --checkpoint or --server"),
            };
            let mut sim = Sim::start(SimConfig::discover()?)?;
            let bar = act_data::progress::bar(episodes as u64, "episodes", "evaluating");
            let r = rollout(&mut sim, policy.as_mut(), &cfg, server.clone(), Some(&bar))?;
            bar.finish_and_clear();
            sim.close()?;
            let [lo, hi] = r.success_ci95;
            println!(
                "{}: success {:.1}% (95% CI {:.1}-{:.1}%) over {} episodes (stages {:?}), mean return {:.1}{}; {}",
                cfg.task.name(),
                r.success_rate * 100.0,
                lo * 100.0,
                hi * 100.0,
                r.episodes.len(),
                r.stage_rates,
                r.mean_return,
                r.chunk_boundary_ratio
                    .map(|b| format!(", chunk boundary ratio {b:.2}"))
                    .unwrap_or_default(),
                cfg.out.join("eval.json").display()
            );
            if json {
                println!(
                    "{}",
                    serde_json::json!({
                        "success_rate": r.success_rate,
                        "success_ci95": r.success_ci95,
                        "stage_rates": r.stage_rates,
                        "stage_ci95": r.stage_ci95,
                        "chunk_boundary_ratio": r.chunk_boundary_ratio,
                        "mean_return": r.mean_return,
                        "episodes": r.episodes,
                    })
                );
            }
            Ok(())
        }
        Command::Curve {
            points,
            task,
            title,
            out,
        } => {
            let pts = act_eval::curve::read_points(&points)?;
            act_eval::curve::plot_curve(&pts, task.into(), &title, &out)?;
            println!(
                "{} evaluations from {} -> {}",
                pts.len(),
                points.display(),
                out.display()
            );
            Ok(())
        }
    }
}
