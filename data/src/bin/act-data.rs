//! `act-data`: inspect, check and prepare LeRobot datasets for ACT.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use act_data::chunk::ChunkConfig;
use act_data::{cli, validate};

#[derive(Parser)]
#[command(
    name = "act-data",
    version,
    about = "Inspect, check and prepare LeRobot datasets (v3.0, v2.1) for ACT"
)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Reads one ALOHA HDF5 episode file and streams it to stdout: `convert --from aloha-hdf5`
    /// reads each file through it, in a process of its own, since libhdf5 can crash on a
    /// damaged file.
    #[command(hide = true)]
    ReadHdf5 { file: PathBuf },
    /// Version, fps, features, episodes, frames, cameras and tasks of a dataset.
    Info {
        /// Dataset directory (holds meta/ and data/).
        dataset: PathBuf,
        /// Print one JSON object instead of the human summary.
        #[arg(long)]
        json: bool,
    },
    /// Compute normalization statistics over all frames (LeRobot's definitions).
    Stats {
        dataset: PathBuf,
        /// Store them in meta/stats.json (written atomically).
        #[arg(long)]
        write: bool,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Check the stored stats normalize the actions: per dimension mean within 0.01 of 0 and std
    /// within 0.05 of 1 (else the stats are stale), no NaN or inf, no constant dimension, and the
    /// playbook's 3σ screen (99.7% within [-3, 3]), and no outlier episode. A dimension under
    /// 99.7% with no outlier episode passes with a heavy-tail warning (real motion). Exits 1 on
    /// failure.
    #[command(
        after_help = "Outlier episodes: on some dimension, the episode's minimum, 10th \
        percentile, median, 90th percentile or maximum is set apart from the other episodes' by a \
        gap of 4 spreads (the spread of that quantile across episodes, 1.4826 x its median \
        absolute deviation, and at least half the dimension's own), in a group of at most a fifth \
        of the episodes at either end. Every such episode is named; real motion that varies \
        from episode to episode is a continuum, with no gap."
    )]
    Validate {
        dataset: PathBuf,
        /// Feature to check.
        #[arg(long, default_value = "action")]
        feature: String,
        /// The playbook's literal rule: any dimension under 99.7% within [-3, 3] fails.
        #[arg(long)]
        strict: bool,
        /// Write a fixed copy of the dataset here (with --reject-outliers or --clip).
        #[arg(long, requires = "fix_mode")]
        fix: Option<PathBuf>,
        /// With --fix: leave out the outlier episodes.
        #[arg(long, group = "fix_mode", requires = "fix")]
        reject_outliers: bool,
        /// With --fix: clip the feature to ±K σ of the stored statistics.
        #[arg(long, group = "fix_mode", requires = "fix", value_name = "K")]
        clip: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// Write the training sample that frame INDEX becomes, under LeRobot's batch key names.
    Sample {
        dataset: PathBuf,
        /// Global frame index.
        #[arg(long)]
        index: usize,
        #[arg(long, default_value_t = 100)]
        chunk_size: usize,
        #[arg(long, default_value_t = 1)]
        n_obs_steps: usize,
        /// Output .safetensors file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Audit every episode's timestamps (jitter, gaps, frame count, drift); with --fix, write a
    /// repaired copy. Writes the report beside the dataset (DATASET.audit.json). Exits 1 when an
    /// episode is flagged and nothing was fixed.
    Audit {
        dataset: PathBuf,
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
        /// Expected control frequency (default: the dataset's fps).
        #[arg(long)]
        expected_fps: Option<f64>,
        /// Expected frames per episode, to catch truncated recordings.
        #[arg(long)]
        expected_frames: Option<usize>,
        /// Write a repaired dataset here: 1-2 dropped frames filled in, drifting or broken
        /// episodes rejected. The source is never touched.
        #[arg(long)]
        fix: Option<PathBuf>,
        /// With --fix: resample every episode to this frequency instead of repairing.
        #[arg(long, requires = "fix")]
        resample: Option<f64>,
    },
    /// Each topic of a ROS bag: its type, message count, mean rate, time span and whether it
    /// carries a header stamp, to choose the `--map`s of `convert --from rosbag`.
    ///
    /// INPUT is a ROS 1 .bag file, a rosbag2 directory (metadata.yaml; sqlite3 or MCAP), an
    /// .mcap file, or a directory of those (each listed).
    Topics {
        input: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Convert episodes from another format into a LeRobot v3.0 dataset.
    ///
    /// aloha-hdf5: a folder of episode_N.hdf5 files. rlds: a TFDS dataset directory
    /// (NAME/VERSION/ with dataset_info.json, features.json and TFRecord shards). By default
    /// steps/observation/state becomes observation.state, every image under steps/observation/
    /// observation.images.<name>, steps/action action, and steps/language_instruction the task;
    /// --map changes that.
    ///
    /// rosbag: one bag (a ROS 1 .bag, a rosbag2 directory, an .mcap file) or a directory of
    /// them, one episode each in name order. Only the --map'ped topics are read; each message's
    /// time is its header stamp where the type has one (else the log time), and the topics are
    /// resampled onto a uniform --fps grid from the latest first message to the earliest last
    /// one: numbers interpolated linearly, cameras the nearest frame. A tick with no message of
    /// a topic within --max-gap is reported as a dropped frame.
    ///
    /// numpy: a folder of .npz files, one episode each, arrays named by LeRobot feature
    /// (observation.state, action, observation.images.NAME as uint8 [T, H, W, 3]) or renamed
    /// with --map ARRAY=FEATURE.
    #[command(
        after_help = "Examples:\n  act-data topics run_01.bag\n  act-data convert --from rosbag bags/ out --fps 30 \\\n    --map /joint_states=observation.state --map /joint_states.velocity=observation.velocity \\\n    --map /leader/joint_states=action --map /cam/image_raw/compressed=observation.images.top"
    )]
    Convert {
        /// Source format.
        #[arg(long = "from", value_enum)]
        from: SourceFormat,
        /// Input folder.
        input: PathBuf,
        /// Output dataset directory (must not exist).
        output: PathBuf,
        /// Frames per second. aloha-hdf5: default the files' control_freq, else 50. rlds (which
        /// has no timestamps): default `fps` in the dataset's metadata.json, else required.
        /// rosbag and numpy: required (rosbag: the grid the topics are resampled onto).
        #[arg(long)]
        fps: Option<f64>,
        /// Task description stored with every frame (rlds: for episodes without a
        /// language_instruction). Default: "ALOHA task" for aloha-hdf5, the dataset's name for
        /// rlds.
        #[arg(long)]
        task: Option<String>,
        /// Store cameras as PNG in the parquet instead of mp4.
        #[arg(long)]
        png: bool,
        /// rlds: the split to convert.
        #[arg(long, default_value = "train")]
        split: String,
        /// rlds: STEP_KEY=FEATURE, e.g. `observation/joint_pos=observation.state`,
        /// `observation/wrist_rgb=observation.images.wrist`, `natural_language_instruction=task`.
        /// Several keys to one feature are concatenated in order (`action/world_vector=action
        /// action/gripper=action`); `KEY=` drops a default.
        /// rosbag: TOPIC[.FIELD]=FEATURE, e.g. `/joint_states=observation.state`,
        /// `/joint_states.velocity=observation.velocity`, `/cam/image_raw=observation.images.top`.
        /// Fields: JointState position (default), velocity, effort; the arrays' data; PoseStamped
        /// pose (default), position, orientation; TwistStamped twist (default), linear, angular.
        /// Several topics to one feature are concatenated in order.
        /// numpy: ARRAY=FEATURE. Repeatable.
        #[arg(long = "map", value_name = "KEY=FEATURE")]
        maps: Vec<String>,
        /// rosbag: where a message's time comes from: its header stamp (where the type has one,
        /// else the log time), or the time the bag logged it.
        #[arg(long, value_enum, default_value = "header")]
        time: TimeArg,
        /// rosbag: seconds without a message of a topic around a tick that make it a dropped
        /// frame (default: 2 periods of --fps).
        #[arg(long)]
        max_gap: Option<f64>,
        /// rosbag: skip a bag that cannot be converted (with a warning) instead of stopping.
        #[arg(long)]
        skip_bad: bool,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Export a LeRobot dataset to another format.
    ///
    /// rlds: a TFDS dataset directory that `tfds.builder_from_directory(OUT).as_dataset(
    /// split="train")` reads without act-rs: observations under steps/observation/, the action,
    /// is_first/is_last/is_terminal, reward (the dataset's next.reward, else 1 on the last step
    /// of an episode recorded as a success, else 0), discount 1 and the task as
    /// language_instruction; fps, the source and the normalization statistics in metadata.json.
    Export {
        /// Target format.
        #[arg(long = "to", value_enum)]
        to: TargetFormat,
        /// LeRobot dataset directory.
        dataset: PathBuf,
        /// Output directory (must not exist).
        output: PathBuf,
        /// How camera frames are encoded.
        #[arg(long, value_enum, default_value = "png")]
        image_format: ImageFormatArg,
        /// JPEG quality (1-100).
        #[arg(long, default_value_t = 95)]
        jpeg_quality: u8,
        /// TFDS dataset name (default: the dataset folder's name in snake_case).
        #[arg(long)]
        name: Option<String>,
        /// Shard size in MB (TFDS's default aim is 200).
        #[arg(long, default_value_t = 200.0)]
        shard_mb: f64,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Plot an episode's first action chunks per dimension, with the camera frame at each chunk start.
    Plot {
        dataset: PathBuf,
        #[arg(long, default_value_t = 0)]
        episode: usize,
        #[arg(long, default_value_t = 3)]
        chunks: usize,
        #[arg(long, default_value_t = 100)]
        chunk_size: usize,
        #[arg(long, default_value = "action")]
        feature: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum SourceFormat {
    /// The original ACT / ALOHA layout: /observations/{qpos,qvel,images/<cam>}, /action.
    AlohaHdf5,
    /// RLDS as TFDS writes it (Open X-Embodiment, RT-X, Octo).
    Rlds,
    /// ROS 1 bags, rosbag2 (sqlite3 or MCAP) and MCAP files.
    Rosbag,
    /// NumPy .npz files, one an episode.
    Numpy,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum TimeArg {
    /// header.stamp where the type has a header, else the log time.
    Header,
    /// The time the bag logged each message.
    Log,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum TargetFormat {
    /// RLDS as TFDS writes it.
    Rlds,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ImageFormatArg {
    /// Lossless.
    Png,
    /// Smaller; within the codec's error.
    Jpeg,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Args::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", act_data::error::report(e.as_ref()));
            ExitCode::from(2)
        }
    }
}

fn run(args: Args) -> Result<ExitCode> {
    match args.command {
        Command::Info { dataset, json } => {
            let ds = cli::open(&dataset)?;
            print!(
                "{}",
                if json {
                    cli::info_json(&ds)?
                } else {
                    cli::info_text(&ds)
                }
            );
        }
        Command::Stats {
            dataset,
            write,
            json,
        } => {
            let ds = cli::open(&dataset)?;
            let stats = cli::compute_stats(&ds)?;
            if write {
                let path = dataset.join("meta/stats.json");
                stats
                    .save(&path)
                    .with_context(|| format!("writing {}", path.display()))?;
                eprintln!("wrote {}", path.display());
            }
            if json || !write {
                print!(
                    "{}",
                    if json {
                        serde_json::to_string_pretty(&stats.to_json())? + "\n"
                    } else {
                        cli::stats_text(&stats)
                    }
                );
            }
        }
        Command::Validate {
            dataset,
            feature,
            strict,
            fix,
            reject_outliers,
            clip,
            json,
        } => {
            let ds = cli::open(&dataset)?;
            let report = act_data::validate::check(&ds, &feature, strict)?;
            let fixed = match (fix, reject_outliers, clip) {
                (Some(out), true, _) => Some(validate::fix(
                    &ds,
                    &report,
                    validate::Fix::RejectOutliers,
                    &out,
                )?),
                (Some(out), false, Some(k)) => {
                    Some(validate::fix(&ds, &report, validate::Fix::Clip(k), &out)?)
                }
                _ => None,
            };
            if json {
                let mut v = serde_json::to_value(&report)?;
                v["fix"] = serde_json::to_value(&fixed)?;
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                print!("{}", cli::validate_text(&report));
                if let Some(f) = &fixed {
                    println!(
                        "wrote {} ({} episodes; {})",
                        f.output.display(),
                        f.episodes_written,
                        f.note
                    );
                }
            }
            if !report.pass && fixed.is_none() {
                return Ok(ExitCode::from(1));
            }
        }
        Command::Sample {
            dataset,
            index,
            chunk_size,
            n_obs_steps,
            out,
        } => {
            let ds = cli::open(&dataset)?;
            let cfg = ChunkConfig {
                chunk_size,
                n_obs_steps,
            };
            let summary = cli::write_sample(&ds, index, &cfg, &out)?;
            print!("{summary}");
        }
        Command::Audit {
            dataset,
            json,
            expected_fps,
            expected_frames,
            fix,
            resample,
        } => {
            let ds = cli::open(&dataset)?;
            let cfg = act_data::audit::AuditConfig {
                expected_fps: expected_fps.unwrap_or(ds.info.fps),
                expected_frames,
            };
            if cli::audit(&ds, &cfg, json, fix.as_deref(), resample)? {
                return Ok(ExitCode::from(1));
            }
        }
        Command::Convert {
            from,
            input,
            output,
            fps,
            task,
            png,
            split,
            maps,
            json,
            time,
            max_gap,
            skip_bad,
        } => match from {
            SourceFormat::AlohaHdf5 => {
                let task = task.unwrap_or_else(|| "ALOHA task".into());
                print!("{}", cli::convert_aloha(&input, &output, fps, task, png)?);
            }
            SourceFormat::Rlds => {
                let maps = maps
                    .iter()
                    .map(|m| act_data::rlds::parse_map(m))
                    .collect::<std::result::Result<Vec<_>, String>>()
                    .map_err(anyhow::Error::msg)?;
                let cfg = act_data::rlds::ImportConfig {
                    fps,
                    split,
                    maps,
                    task,
                    image_storage: if png {
                        act_data::writer::ImageStorage::Png
                    } else {
                        act_data::writer::ImageStorage::Video
                    },
                };
                let report = act_data::rlds::import(&input, &output, &cfg)?;
                print!("{}", cli::rlds_import_summary(&report, json)?);
            }
            SourceFormat::Rosbag => {
                let fps = fps.context("--from rosbag needs --fps: the rate to resample onto")?;
                let maps = maps
                    .iter()
                    .map(|m| act_data::rosbag::parse_map(m))
                    .collect::<std::result::Result<Vec<_>, String>>()
                    .map_err(anyhow::Error::msg)?;
                if maps.is_empty() {
                    print!("{}", cli::topics(&input, false)?);
                    eprintln!(
                        "nothing to convert: map the topics above with --map TOPIC[.FIELD]=FEATURE, \
                         e.g. --map /joint_states=observation.state --map /cmd=action \
                         --map /cam/image_raw=observation.images.top"
                    );
                    return Ok(ExitCode::from(2));
                }
                let mut cfg = act_data::rosbag::ImportConfig::new(fps, maps);
                cfg.task = task;
                cfg.time = match time {
                    TimeArg::Header => act_data::rosbag::TimeSource::Header,
                    TimeArg::Log => act_data::rosbag::TimeSource::Log,
                };
                cfg.max_gap = max_gap;
                cfg.skip_bad = skip_bad;
                if png {
                    cfg.image_storage = act_data::writer::ImageStorage::Png;
                }
                let report = act_data::rosbag::import(&input, &output, &cfg)?;
                print!("{}", cli::rosbag_import_summary(&report, json)?);
            }
            SourceFormat::Numpy => {
                let fps = fps.context("--from numpy needs --fps")?;
                let maps = maps
                    .iter()
                    .map(|m| act_data::numpy::parse_map(m))
                    .collect::<std::result::Result<Vec<_>, String>>()
                    .map_err(anyhow::Error::msg)?;
                let mut cfg = act_data::numpy::ImportConfig::new(fps, maps);
                cfg.task = task;
                if png {
                    cfg.image_storage = act_data::writer::ImageStorage::Png;
                }
                let report = act_data::numpy::import(&input, &output, &cfg)?;
                print!("{}", cli::numpy_import_summary(&report, json)?);
            }
        },
        Command::Topics { input, json } => print!("{}", cli::topics(&input, json)?),
        Command::Export {
            to: TargetFormat::Rlds,
            dataset,
            output,
            image_format,
            jpeg_quality,
            name,
            shard_mb,
            json,
        } => {
            let cfg = act_data::rlds::ExportConfig {
                image_format: match image_format {
                    ImageFormatArg::Png => act_data::rlds::ImageFormat::Png,
                    ImageFormatArg::Jpeg => act_data::rlds::ImageFormat::Jpeg,
                },
                jpeg_quality,
                name,
                shard_bytes: (shard_mb * 1024.0 * 1024.0).max(1.0) as u64,
                ..Default::default()
            };
            let report = act_data::rlds::export(&dataset, &output, &cfg)?;
            print!("{}", cli::rlds_export_summary(&report, json)?);
        }
        #[cfg(feature = "hdf5")]
        Command::ReadHdf5 { file } => {
            let stdout = std::io::stdout();
            act_data::aloha::write_episode(&file, &mut std::io::BufWriter::new(stdout.lock()))?;
        }
        #[cfg(not(feature = "hdf5"))]
        Command::ReadHdf5 { .. } => {
            anyhow::bail!("act-data was built without the `hdf5` feature");
        }
        Command::Plot {
            dataset,
            episode,
            chunks,
            chunk_size,
            feature,
            out,
        } => {
            let ds = cli::open(&dataset)?;
            let frames = act_data::sample::DirectFrames::new(&ds, None);
            act_data::plot::plot_chunks(&ds, &frames, episode, chunks, chunk_size, &feature, &out)?;
            eprintln!("wrote {}", out.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
