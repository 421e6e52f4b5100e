//! act-train: trains an ACT policy from a TOML recipe, resumes a run, exports a checkpoint.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use act_model::Preset;
use act_train::checkpoint;
use act_train::trainer::RunOptions;
use act_train::{TrainConfig, train};
use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "act-train",
    version,
    about = "Train an ACT policy on a LeRobot dataset (LeRobot's recipe: AdamW, backbone lr, global grad-norm clip).",
    long_about = "Train an ACT policy on a LeRobot dataset.\n\n\
        A run writes OUTPUT/metrics.jsonl, OUTPUT/loss.png and OUTPUT/checkpoints/<step>/ (LeRobot's \
        layout plus training_state/; checkpoints/last points at the newest). Ctrl-C saves a checkpoint \
        and exits; --resume continues exactly where a run stopped.\n\n\
        Examples:\n  act-train --config configs/aloha_sim_state.toml\n  \
        act-train --config configs/aloha.toml --set training.steps=2000 --set output.dir=outputs/try\n  \
        act-train --resume outputs/try --set training.steps=4000\n  \
        act-train --config configs/aloha_sim_state.toml --until 1000   (then --resume: same run)\n  \
        act-train export outputs/try/checkpoints/last --format lerobot exported/",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(clap::Args)]
struct RunArgs {
    /// The run's TOML file (sections [dataset], [policy], [training], [device], [output]).
    #[arg(long, required_unless_present = "resume")]
    config: Option<PathBuf>,
    /// Override one key, e.g. --set training.steps=500 (repeatable; the value in TOML syntax).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Continue a run: a checkpoint directory, or a run directory (its checkpoints/last). The
    /// checkpoint's train_config.toml is used, with --set applied (e.g. more training.steps).
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Print the final summary as one JSON line.
    #[arg(long)]
    json: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Write step N's gradients (before clipping, under LeRobot's parameter names) to
    /// OUTPUT_DIR/grads-step-N.safetensors: to compare devices or builds.
    #[arg(long, value_name = "N")]
    dump_grads: Option<u64>,
    /// Stop after step STEP with a checkpoint; `--resume` continues later. The learning-rate
    /// schedule still spans training.steps, so a run trained in segments equals the
    /// uninterrupted run (e.g. to evaluate the policy between segments).
    #[arg(long, value_name = "STEP")]
    until: Option<u64>,
    /// Skip `act-train doctor` at the end of the run (it writes RUN/doctor.json).
    #[arg(long)]
    no_doctor: bool,
}

#[derive(Subcommand)]
enum Command {
    /// Write the files LeRobot's ACTPolicy.from_pretrained (and make_pre_post_processors) loads.
    Export {
        /// A checkpoint directory (or a run directory: its checkpoints/last).
        checkpoint: PathBuf,
        #[arg(long, value_enum, default_value = "lerobot")]
        format: Format,
        /// The directory to create.
        out: PathBuf,
    },
    /// Time training steps on random inputs (no dataset): the step PyTorch LeRobot is compared on
    /// (scripts/bench-train-vs-pytorch.sh).
    Bench {
        #[arg(long, value_enum, default_value = "aloha96x128")]
        preset: Preset,
        #[arg(long, default_value_t = 8)]
        batch_size: usize,
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// CPU threads (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// `cpu`, or `wgpu` (a binary built with `--features wgpu`; steps timed once the device
        /// has finished them).
        #[arg(long, default_value = "cpu", value_parser = ["cpu", "wgpu"])]
        device: String,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Also time the CPU kernels by op group (convolutions, the transformer's products,
        /// softmax, layer norm, dropout, burn's own ops, the optimizer) against the measured
        /// fp32 peak. `ACT_RS_MAX_ISA=avx2` runs the kernels as on an AVX2-only CPU.
        #[arg(long)]
        profile: bool,
    },
    /// The ACT guide's failure table as checks on a policy and its data: the KL in the guide's
    /// band, near-constant actions, inputs the policy ignores, too few demonstrations and, for
    /// a run directory, a rising held-out loss and a loss still falling. Prints a table (or
    /// JSON with --json) and exits 1 when a check fails.
    Doctor {
        /// A run directory: its last checkpoint, the dataset it trained on, its metrics.
        run: Option<PathBuf>,
        /// A checkpoint directory (act-rs's or LeRobot's), with --dataset, instead of a run.
        #[arg(long, conflicts_with = "run", requires = "dataset")]
        checkpoint: Option<PathBuf>,
        /// The LeRobot dataset to examine the checkpoint on.
        #[arg(long, requires = "checkpoint")]
        dataset: Option<PathBuf>,
        /// Dataset frames examined, evenly spaced (all when the dataset has fewer).
        #[arg(long, default_value_t = act_train::doctor::DEFAULT_FRAMES)]
        frames: usize,
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Lerobot,
}

/// The system allocator, timed while `bench --profile` runs.
#[global_allocator]
static ALLOC: act_model::cpu::profile::TimedAlloc = act_model::cpu::profile::TimedAlloc;

/// Errors are printed with each cause once (our errors already show their source).
fn main() -> std::process::ExitCode {
    act_data::error::exit_code(cli_main())
}

fn cli_main() -> Result<()> {
    act_train::keep_freed_memory();
    act_model::cpu::isa::check_env().map_err(anyhow::Error::msg)?;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Export {
            checkpoint: ckpt,
            format: Format::Lerobot,
            out,
        }) => {
            let dir = checkpoint::resolve(&ckpt)?;
            checkpoint::export_lerobot(&dir, &out)?;
            println!("exported {} -> {}", dir.display(), out.display());
            Ok(())
        }
        Some(Command::Bench {
            preset,
            batch_size,
            steps,
            threads,
            device,
            json,
            profile,
        }) => {
            if let Some(n) = threads {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build_global()
                    .context("setting the thread count")?;
            }
            let (c, cams, name) = preset.config();
            if steps == 0 || batch_size == 0 {
                bail!("--steps and --batch-size must be at least 1");
            }
            let r = act_train::bench::run(
                &act_train::bench::BenchSpec {
                    config: &c,
                    cameras: &cams,
                    name,
                    batch_size,
                    steps,
                    profile,
                },
                &act_model::runtime::device(&device)?,
            )?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!("{}", r.summary());
            }
            Ok(())
        }
        Some(Command::Doctor {
            run,
            checkpoint,
            dataset,
            frames,
            json,
        }) => {
            if frames == 0 {
                bail!("--frames must be at least 1");
            }
            let report = match (run, checkpoint, dataset) {
                (Some(run), _, _) => act_train::doctor::examine_run(&run, frames)?,
                (None, Some(c), Some(d)) => act_train::doctor::examine(&c, &d, frames)?,
                _ => bail!("give a run directory, or --checkpoint and --dataset"),
            };
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", report.text());
            }
            if report.failed() {
                std::process::exit(1);
            }
            Ok(())
        }
        None => run(cli.run),
    }
}

fn run(a: RunArgs) -> Result<()> {
    let cfg = match (&a.resume, &a.config) {
        (Some(r), None) => {
            let dir = checkpoint::resolve(r)?;
            TrainConfig::load(&dir.join("train_config.toml"), &a.overrides)?
        }
        (None, Some(c)) => TrainConfig::load(c, &a.overrides)?,
        (Some(_), Some(_)) => bail!(
            "--resume uses the checkpoint's own train_config.toml; change keys with --set instead of --config"
        ),
        (None, None) => bail!("give --config FILE or --resume DIR"),
    };
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                // A second Ctrl-C: the user insists.
                std::process::exit(130);
            }
            eprintln!("\ninterrupt: saving a checkpoint after this step (Ctrl-C again to abort)");
        })
        .context("installing the Ctrl-C handler")?;
    }
    let out = train(
        &cfg,
        &RunOptions {
            resume: a.resume.clone(),
            stop: Some(stop),
            progress: !a.quiet,
            dump_grads: a.dump_grads,
            until: a.until,
        },
    )?;
    // The guide's failure table on the finished run, beside its checkpoints.
    let finished = !out.interrupted && out.steps_done >= out.steps_total;
    let doctor = if finished && !a.no_doctor {
        match act_train::doctor::write_run_report(&out.run_dir, act_train::doctor::DEFAULT_FRAMES) {
            Ok(report) => {
                if !a.json && !a.quiet {
                    eprint!("{}", report.text());
                }
                for c in report
                    .checks
                    .iter()
                    .filter(|c| c.status != act_train::doctor::Status::Ok)
                {
                    tracing::warn!("doctor: {}: {}", c.check, c.message);
                }
                Some(out.run_dir.join("doctor.json"))
            }
            Err(e) => {
                tracing::warn!("act-train doctor could not examine the run: {e}");
                None
            }
        }
    } else {
        None
    };
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "doctor": doctor,
                "run_dir": out.run_dir,
                "checkpoint": out.last_checkpoint,
                "steps": out.steps_done,
                "steps_total": out.steps_total,
                "last_loss": out.last_loss,
                "interrupted": out.interrupted,
            })
        );
    } else {
        println!(
            "{} at step {} of {}: last loss {:.4}; checkpoint {}",
            if out.interrupted {
                "interrupted"
            } else if out.steps_done < out.steps_total {
                "paused"
            } else {
                "done"
            },
            out.steps_done,
            out.steps_total,
            out.last_loss,
            out.last_checkpoint.display()
        );
    }
    if out.interrupted {
        eprintln!("resume with: act-train --resume {}", out.run_dir.display());
        std::process::exit(130);
    }
    Ok(())
}
