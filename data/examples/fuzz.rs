//! A longer run of the seeded mutation tests: real inputs (a LeRobot dataset's files, an RLDS
//! TFRecord shard, ROS bags of every storage, an ALOHA HDF5 episode, `.npz` episodes) mutated and read for N minutes,
//! round-robin. Prints the inputs tried per parser, how many were refused with an error, and the
//! panics (there must be none); exits 1 on a panic.
//!
//! ```text
//! cargo run -p act-data --example fuzz -- --minutes 5 [--seed 1] [--keep DIR]
//! ```
//!
//! `--keep DIR` writes each input to DIR/current.bin (and its number and parser to
//! DIR/current.txt) before reading it, so a crash that no test can catch (an abort, the kernel's
//! OOM killer) leaves its input behind.
//!
//! ```text
//! ```

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use act_data::mutate::{Mutator, refused};

/// One parser: the file it mutates (inside a copy of `fixture`) and how it reads the copy.
struct Target {
    name: &'static str,
    fixture: &'static str,
    file: &'static str,
    /// Reads the copy: its directory and the mutated file in it.
    read: fn(&Path, &Path) -> act_data::Result<()>,
}

fn dataset(dir: &Path, _: &Path) -> act_data::Result<()> {
    let ds = act_data::LeRobotDataset::open(dir)?;
    let frames = act_data::sample::DirectFrames::new(&ds, None);
    let cfg = act_data::chunk::ChunkConfig {
        chunk_size: 10,
        n_obs_steps: 1,
    };
    for i in [0, ds.num_frames() / 2, ds.num_frames().saturating_sub(1)] {
        act_data::sample::build_sample(&ds, &frames, i, &cfg)?;
    }
    Ok(())
}

fn rlds(dir: &Path, _: &Path) -> act_data::Result<()> {
    let cfg = act_data::rlds::ImportConfig {
        image_storage: act_data::writer::ImageStorage::Png,
        ..Default::default()
    };
    let out = tempfile::tempdir().map_err(|e| act_data::DataError::io(dir, e))?;
    act_data::rlds::import(dir, &out.path().join("out"), &cfg).map(|_| ())
}

fn bag(_: &Path, path: &Path) -> act_data::Result<()> {
    let maps = [
        "/joint_states=observation.state",
        "/cmd=action",
        "/wrist/jpeg=observation.images.w",
    ];
    let maps = maps
        .iter()
        .filter_map(|m| act_data::rosbag::parse_map(m).ok())
        .collect();
    act_data::rosbag::read_episode(path, &act_data::rosbag::ImportConfig::new(50.0, maps))
        .map(|_| ())
}

/// Through `act-data read-hdf5` (target/debug/act-data beside this example), as the command
/// reads them: libhdf5 can crash on a damaged file.
fn hdf5(_: &Path, path: &Path) -> act_data::Result<()> {
    let exe = std::env::current_exe()
        .ok()
        .and_then(|e| Some(e.parent()?.parent()?.join("act-data")))
        .filter(|e| e.is_file())
        .ok_or_else(|| {
            act_data::DataError::Invalid("build act-data first: cargo build -p act-data".into())
        })?;
    act_data::aloha::episode_frames(path, Some(&exe)).map(|_| ())
}

fn npz(_: &Path, path: &Path) -> act_data::Result<()> {
    act_data::numpy::read_npz(path).map(|_| ())
}

const TARGETS: [Target; 10] = [
    Target {
        name: "info.json",
        fixture: "v30_state",
        file: "meta/info.json",
        read: dataset,
    },
    Target {
        name: "stats.json",
        fixture: "v30_state",
        file: "meta/stats.json",
        read: dataset,
    },
    Target {
        name: "episodes parquet",
        fixture: "v30_state",
        file: "meta/episodes/chunk-000/file-000.parquet",
        read: dataset,
    },
    Target {
        name: "data parquet",
        fixture: "v30_state",
        file: "data/chunk-000/file-000.parquet",
        read: dataset,
    },
    Target {
        name: "TFRecord",
        fixture: "rlds_tfds",
        file: "act_rlds_fixture-train.tfrecord-00000-of-00002",
        read: rlds,
    },
    Target {
        name: "ROS 1 bag",
        fixture: "rosbag/ros1",
        file: "ep_000.bag",
        read: bag,
    },
    Target {
        name: "ROS 1 bag (LZ4)",
        fixture: "rosbag/ros1_compressed",
        file: "ep_000.bag",
        read: bag,
    },
    Target {
        name: "MCAP (zstd)",
        fixture: "rosbag/mcap",
        file: "ep_001.mcap",
        read: bag,
    },
    Target {
        name: "ALOHA HDF5",
        fixture: "aloha_hdf5",
        file: "episode_0.hdf5",
        read: hdf5,
    },
    Target {
        name: ".npz",
        fixture: "numpy/episodes",
        file: "episode_1.npz",
        read: npz,
    },
];

fn copy_dir(src: &Path, dst: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dst)?;
    for e in std::fs::read_dir(src)? {
        let p = e?.path();
        let to = dst.join(p.file_name().unwrap_or_default());
        if p.is_dir() {
            copy_dir(&p, &to)?
        } else {
            std::fs::copy(&p, &to).map(|_| ())?
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |k: &str| {
        args.iter()
            .position(|a| a == k)
            .and_then(|i| args.get(i + 1))
    };
    let minutes: f64 = arg("--minutes").map_or(Ok(1.0), |v| v.parse())?;
    let seed: u64 = arg("--seed").map_or(Ok(1), |v| v.parse())?;
    let keep = arg("--keep").map(PathBuf::from);
    if let Some(k) = &keep {
        std::fs::create_dir_all(k)?;
    }
    let fixtures = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures");
    let mut rng = Mutator::new(seed);
    let mut counts = vec![(0usize, 0usize, 0usize); TARGETS.len()];
    let end = Instant::now() + Duration::from_secs_f64(minutes * 60.0);
    let start = Instant::now();
    let mut k = 0;
    while Instant::now() < end {
        let t = &TARGETS[k % TARGETS.len()];
        let tmp = tempfile::tempdir()?;
        let dir = tmp.path().join("in");
        copy_dir(&fixtures.join(t.fixture), &dir)?;
        let file = dir.join(t.file);
        let bytes = std::fs::read(&file)?;
        std::fs::write(&file, rng.mutate(&bytes))?;
        // Where a crash (an abort, the OOM killer) leaves the input that caused it.
        if let Some(keep) = &keep {
            std::fs::write(keep.join("current.txt"), format!("{k} {}\n", t.name))?;
            std::fs::copy(&file, keep.join("current.bin"))?;
        }
        let c = &mut counts[k % TARGETS.len()];
        c.0 += 1;
        match refused(|| (t.read)(&dir, &file)) {
            Ok(true) => c.1 += 1,
            Ok(false) => {}
            Err(p) => {
                c.2 += 1;
                eprintln!("PANIC {} (seed {seed}, input {k}): {p}", t.name);
            }
        }
        k += 1;
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{k} mutated inputs in {secs:.0} s ({:.0}/s), seed {seed}",
        k as f64 / secs
    );
    println!(
        "{:<20} {:>8} {:>8} {:>7}",
        "parser", "inputs", "refused", "panics"
    );
    for (t, (n, refused, panics)) in TARGETS.iter().zip(&counts) {
        println!("{:<20} {n:>8} {refused:>8} {panics:>7}", t.name);
    }
    let panics: usize = counts.iter().map(|c| c.2).sum();
    if panics > 0 {
        anyhow::bail!("{panics} panics");
    }
    Ok(())
}
