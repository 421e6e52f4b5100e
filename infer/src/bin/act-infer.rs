//! `act-infer`: run an ACT policy on observations, and measure its latency.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use burn::tensor::Device;
use clap::{Parser, Subcommand, ValueEnum};

use act_infer::Policy;
use act_infer::checkpoint::read_config;
use act_infer::protocol::ServeMode;
use act_infer::serve::{ServeConfig, Source};
use act_infer::serve_bench::ServeBenchConfig;
use act_model::Preset;

#[derive(Parser)]
#[command(
    name = "act-infer",
    version,
    about = "Run an ACT policy (act-rs or LeRobot checkpoint), serve it to a robot, measure its latency"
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

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    /// Each request returns the whole chunk [chunk_size, action_dim] (openpi's meaning).
    Chunk,
    /// Each connection keeps its own action queue or ensembler; each request returns one action.
    Step,
}

#[derive(Subcommand)]
enum Command {
    /// The GPU adapters wgpu finds here (name, graphics API, type, driver), one JSON object per
    /// line, `"default": true` on the one `--device wgpu` uses. Nothing found is an error that
    /// says why (a binary without the `wgpu` feature, or no Vulkan/Metal/DX12 driver).
    Devices,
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
        /// Also time the CPU kernels by op group (convolutions, the transformer's products,
        /// softmax, layer norm, burn's own ops) against the measured fp32 peak, over --iters
        /// more chunks. `ACT_RS_MAX_ISA=avx2` runs the kernels as on an AVX2-only CPU.
        #[arg(long)]
        profile: bool,
    },
    /// Serve the policy over openpi's websocket protocol (msgpack observations keyed by LeRobot's
    /// feature names in, `actions` out), for robot stacks in any language; the `openpi-client`
    /// Python package works against it unchanged. Prints `listening on ws://HOST:PORT` on stdout.
    #[command(after_help = "Examples:\n  \
        act-infer serve --checkpoint outputs/run/checkpoints/last\n  \
        act-infer serve --checkpoint CKPT --mode step --ensemble 0.01 --host 0.0.0.0 --api-key \"$KEY\"\n  \
        act-infer serve --checkpoint CKPT --mode step --query-freq 5 --temperature 10")]
    Serve {
        /// A checkpoint directory (act-train's, or LeRobot's save_pretrained layout).
        #[arg(long, required_unless_present = "preset")]
        checkpoint: Option<PathBuf>,
        /// Serve random weights of a preset's shapes instead of a checkpoint (for benchmarks).
        #[arg(long, value_enum, conflicts_with = "checkpoint")]
        preset: Option<Preset>,
        /// The address to bind; 0.0.0.0 exposes the policy to the network (set --api-key then).
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// 0 picks a free port.
        #[arg(long, default_value_t = 8000)]
        port: u16,
        #[arg(long, value_enum, default_value = "cpu")]
        device: DeviceArg,
        /// CPU threads for the network (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// What a request returns.
        #[arg(long, value_enum, default_value = "chunk")]
        mode: ModeArg,
        /// Step mode: LeRobot's temporal ensembling with this coefficient (predicts every step).
        #[arg(long)]
        ensemble: Option<f64>,
        /// Step mode, action queue: actions executed from each chunk (default: the checkpoint's).
        #[arg(long)]
        n_action_steps: Option<usize>,
        /// Step mode: the ACT guide's loop, a new chunk every N steps blended with the stored ones.
        #[arg(long)]
        query_freq: Option<usize>,
        /// The blend's temperature: weights exp(-age / temperature), newest chunk weighted most.
        #[arg(long, default_value_t = 10.0, requires = "query_freq")]
        temperature: f64,
        /// Require `Authorization: Api-Key <KEY>` on the handshake (401 otherwise).
        #[arg(long, env = "ACT_INFER_API_KEY")]
        api_key: Option<String>,
        /// Connections past this many are closed with 1013 and a reason.
        #[arg(long, default_value_t = 16)]
        max_clients: usize,
        /// Inference workers, each with its own copy of the network.
        #[arg(long, default_value_t = 1)]
        workers: usize,
        /// Close connections silent for this many seconds (0: never).
        #[arg(long, default_value_t = 0)]
        idle_timeout: u64,
        /// The largest camera frame accepted, in pixels (frames are resized to the checkpoint's).
        #[arg(long, default_value_t = act_infer::protocol::DEFAULT_MAX_FRAME_PIXELS)]
        max_frame_pixels: usize,
        /// Step mode: run the network once, result discarded, this many ticks before a
        /// connection needs its next chunk, so that chunk runs on a warm CPU (0: never). After
        /// a second idle a chunk can take twice as long.
        #[arg(long, default_value_t = 2)]
        warm_ahead: usize,
        /// Step mode with the action queue: when K actions remain, predict the next chunk from
        /// the current observation in the background and continue from its matching action, so
        /// no tick waits for the network. Not LeRobot's queue (which predicts on the tick the
        /// queue empties): the chunk is conditioned on an observation K+1 ticks old.
        #[arg(long, default_value_t = 0, value_name = "K")]
        prefetch: usize,
    },
    /// A closed control loop at a fixed rate against a server: request latency p50/p90/p99/max,
    /// the server's infer time, the overhead (latency minus infer), missed deadlines, the rate.
    ServeBench {
        #[arg(long, default_value = "ws://127.0.0.1:8000")]
        url: String,
        #[arg(long, default_value_t = 50.0)]
        hz: f64,
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        #[arg(long, default_value_t = 1)]
        clients: usize,
        /// Send camera frames of this size (HxW, uint8; the server resizes): e.g. 480x640.
        #[arg(long, value_parser = act_infer::parse_size)]
        frame_size: Option<(usize, usize)>,
        #[arg(long, env = "ACT_INFER_API_KEY")]
        api_key: Option<String>,
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
    },
}

fn set_threads(threads: Option<usize>) -> Result<usize> {
    let threads =
        threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .context("setting the thread count")?;
    Ok(threads)
}

fn device(d: DeviceArg) -> Result<Device> {
    Ok(act_model::runtime::device(match d {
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

/// The system allocator, timed while `bench --profile` runs.
#[global_allocator]
static ALLOC: act_model::cpu::profile::TimedAlloc = act_model::cpu::profile::TimedAlloc;

fn main() -> Result<()> {
    act_model::cpu::isa::check_env().map_err(anyhow::Error::msg)?;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Args::parse().command {
        Command::Devices => {
            if !cfg!(feature = "wgpu-backend") {
                anyhow::bail!(
                    "this binary was built without the `wgpu` feature (cargo build --release --features wgpu)"
                );
            }
            let all = act_model::runtime::wgpu_adapters();
            if all.is_empty() {
                anyhow::bail!(
                    "wgpu finds no adapter: no Vulkan, Metal or DX12 driver is installed (Linux: a GPU driver with its Vulkan ICD, or Mesa's lavapipe for a software one)"
                );
            }
            let default = act_model::runtime::default_wgpu_adapter();
            for a in all {
                let mut v = serde_json::to_value(&a)?;
                v["default"] = serde_json::json!(
                    default
                        .as_ref()
                        .is_some_and(|d| d.name == a.name && d.backend == a.backend)
                );
                v["fusion"] = serde_json::json!(act_model::runtime::fusion());
                println!("{v}");
            }
        }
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
            profile,
        } => {
            if profile && matches!(d, DeviceArg::Wgpu) {
                anyhow::bail!("--profile times the CPU kernels: use --device cpu");
            }
            let threads = set_threads(threads)?;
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
                profile,
            )?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!("{}", r.summary());
            }
        }
        Command::Serve {
            checkpoint,
            preset: p,
            host,
            port,
            device: d,
            threads,
            mode,
            ensemble,
            n_action_steps,
            query_freq,
            temperature,
            api_key,
            max_clients,
            workers,
            idle_timeout,
            max_frame_pixels,
            warm_ahead,
            prefetch,
        } => {
            set_threads(threads)?;
            let source = match (checkpoint, p) {
                (Some(c), _) => Source::Checkpoint(c),
                (None, Some(p)) => Source::Preset(p),
                (None, None) => anyhow::bail!("give --checkpoint or --preset"),
            };
            let cfg = ServeConfig {
                source,
                host,
                port,
                device: match d {
                    DeviceArg::Cpu => "cpu".into(),
                    DeviceArg::Wgpu => "wgpu".into(),
                },
                mode: match mode {
                    ModeArg::Chunk => ServeMode::Chunk,
                    ModeArg::Step => ServeMode::Step,
                },
                ensemble,
                blend: query_freq.map(|q| (q, temperature)),
                n_action_steps,
                api_key: api_key.filter(|k| !k.is_empty()),
                max_clients,
                workers,
                idle_timeout: (idle_timeout > 0)
                    .then(|| std::time::Duration::from_secs(idle_timeout)),
                max_frame_pixels,
                warm_ahead,
                prefetch,
            };
            act_infer::serve::run(cfg, |addr| {
                println!("listening on ws://{addr}");
                let _ = std::io::Write::flush(&mut std::io::stdout());
            })?;
        }
        Command::ServeBench {
            url,
            hz,
            seconds,
            clients,
            frame_size,
            api_key,
            json,
        } => {
            let r = act_infer::serve_bench::run(&ServeBenchConfig {
                url,
                api_key,
                hz,
                seconds,
                clients,
                frame_size,
            })?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{} ({} mode): {} clients at {} Hz for {} s, {} requests of {} bytes, {:.1} Hz a client",
                    r.url, r.mode, r.clients, r.hz, r.seconds, r.requests, r.frame_bytes, r.rate_hz
                );
                for (n, s) in [
                    ("latency", &r.latency),
                    ("server infer", &r.infer),
                    ("overhead", &r.overhead),
                    ("server decode", &r.decode),
                ] {
                    println!(
                        "{n:<14} p50 {:8.3} ms  p90 {:8.3}  p99 {:8.3}  max {:8.3}",
                        s.p50_ms, s.p90_ms, s.p99_ms, s.max_ms
                    );
                }
                println!(
                    "missed deadlines ({:.1} ms): {} of {} ({:.2}%)",
                    1e3 / r.hz,
                    r.missed,
                    r.requests,
                    r.missed_share * 100.0
                );
            }
        }
    }
    Ok(())
}
