//! `act-infer`: run an ACT policy on observations, and measure its latency.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use burn::tensor::Device;
use clap::{Parser, Subcommand, ValueEnum};

use act_infer::Policy;
use act_infer::checkpoint::read_config;
use act_model::Preset;

#[derive(Parser)]
#[command(
    name = "act-infer",
    version,
    about = "Run an ACT policy (act-rs or LeRobot checkpoint) and measure its latency"
)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceArg {
    Cpu,
    Wgpu,
}

#[derive(Subcommand)]
enum Command {
    /// Predict action chunks for a batch of observations (LeRobot batch key names, robot units,
    /// images float [B, 3, H, W] in [0, 1]); writes `action` [B, chunk, A].
    Predict {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
        #[arg(long, value_enum, default_value = "cpu")]
        device: DeviceArg,
    },
    /// Latency of one chunk and of select_action (ensembling and queue), first call, peak RSS.
    Bench {
        /// A checkpoint directory; otherwise --config or --preset with random weights.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// A LeRobot ACT config.json, with random weights.
        #[arg(long, conflicts_with = "checkpoint")]
        config: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "aloha")]
        preset: Preset,
        #[arg(long, value_enum, default_value = "cpu")]
        device: DeviceArg,
        /// CPU threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        #[arg(long, default_value_t = 20)]
        iters: usize,
        #[arg(long)]
        json: bool,
        /// Run the network as trained: batch norms unfolded, the decoder's constant self-attention
        /// recomputed every call (to measure what inference preparation buys).
        #[arg(long)]
        no_prepare: bool,
    },
}

fn device(d: DeviceArg) -> Result<Device> {
    Ok(act_model::device(match d {
        DeviceArg::Cpu => "cpu",
        DeviceArg::Wgpu => "wgpu",
    })?)
}

fn preset(
    p: Preset,
) -> (
    act_model::ActConfig,
    act_infer::checkpoint::CameraShapes,
    String,
) {
    let (c, cams, name) = p.config();
    (c, cams, name.to_string())
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Args::parse().command {
        Command::Predict {
            checkpoint,
            input,
            output,
            device: d,
        } => {
            let policy = Policy::load(&checkpoint, &device(d)?)
                .with_context(|| format!("loading {}", checkpoint.display()))?;
            let batch = act_model::weights::read_safetensors_f32(&input)?;
            let (shape, v) = policy.predict_batch(&batch)?;
            let named = BTreeMap::from([("action".to_string(), (shape.clone(), v))]);
            act_model::weights::write_safetensors_f32(&output, &named, None)?;
            eprintln!("wrote {} (action {shape:?})", output.display());
        }
        Command::Bench {
            checkpoint,
            config,
            preset: p,
            device: d,
            threads,
            iters,
            json,
            no_prepare,
        } => {
            let threads = threads
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build_global()
                .context("setting the thread count")?;
            let dev = device(d)?;
            let (mut policy, name) = match (checkpoint, config) {
                (Some(c), _) => (
                    Policy::load_with(&c, &dev, !no_prepare)?,
                    c.display().to_string(),
                ),
                (None, Some(cfg)) => {
                    let (c, cams) = read_config(&cfg)?;
                    (
                        Policy::random(c, cams, &dev, !no_prepare)?,
                        format!("{} (random weights)", cfg.display()),
                    )
                }
                (None, None) => {
                    let (c, cams, name) = preset(p);
                    (
                        Policy::random(c, cams, &dev, !no_prepare)?,
                        format!("{name}, random weights"),
                    )
                }
            };
            let r = act_infer::bench::run(
                &mut policy,
                iters.max(1),
                match d {
                    DeviceArg::Cpu => "cpu (burn Flex)".into(),
                    DeviceArg::Wgpu => "wgpu".into(),
                },
                threads,
                name,
            )?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: {} threads, {} iterations",
                    r.config, r.threads, r.iters
                );
                println!("first call        {:8.1} ms", r.first_call_ms);
                for (n, l) in [
                    ("chunk", &r.chunk),
                    ("select (ensemble)", &r.select_ensemble),
                    ("select (queue)", &r.select_queue),
                ] {
                    println!(
                        "{n:<18}median {:8.2} ms  p90 {:8.2}  p99 {:8.2}  max {:8.2}  -> sustains {:7.1} Hz",
                        l.median_ms, l.p90_ms, l.p99_ms, l.max_ms, l.hz
                    );
                }
                println!("peak RSS          {:8.0} MB", r.peak_rss_mb);
            }
        }
    }
    Ok(())
}
