//! ROS bag conversion throughput on a recording like a real teleoperation bag: two JPEG cameras
//! at 480x640 and 30 Hz, joint states at 100 Hz and commands at 50 Hz
//! (tests/interop/make_rosbag_bench.py writes one). Three stages in frames per second (a frame:
//! one tick of the 30 fps grid, two camera images); the first two are medians of RUNS, the last
//! (bound by the AV1 encoder) runs once:
//! - read: every message of the mapped topics out of the storage (decompressed, not decoded);
//! - read + decode: the episode on the clock in memory, JPEGs decoded ([`read_episode`]);
//! - end to end: the LeRobot dataset written, cameras encoded to AV1 video ([`import`]).
//!
//! ```text
//! python tests/interop/make_rosbag_bench.py /tmp/bench_mcap --minutes 2
//! cargo bench -p act-data --bench rosbag --profile dev -- /tmp/bench_mcap [RUNS]
//! tests/interop/time_rosbags_read.py /tmp/bench_mcap     # the rosbags + Pillow reference
//! ```

use std::path::Path;
use std::time::Instant;

use act_data::rosbag::{Bag, ImportConfig, import, parse_map, read_episode};

const MAPS: [&str; 4] = [
    "/joint_states=observation.state",
    "/leader/command=action",
    "/cam_high/image_raw/compressed=observation.images.cam_high",
    "/cam_wrist/image_raw/compressed=observation.images.cam_wrist",
];

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let Some(bag_path) = args.first() else {
        anyhow::bail!("usage: cargo bench -p act-data --bench rosbag -- BAG [RUNS]");
    };
    let runs: usize = args.get(1).map_or(Ok(3), |r| r.parse())?;
    let path = Path::new(bag_path);
    let cfg = ImportConfig::new(
        30.0,
        MAPS.iter()
            .map(|m| parse_map(m))
            .collect::<Result<_, _>>()
            .map_err(anyhow::Error::msg)?,
    );
    let mut read = Vec::new();
    let mut decode = Vec::new();
    let mut full = Vec::new();
    let mut frames = 0;
    let mut bytes = 0usize;
    for _ in 0..runs {
        let t = Instant::now();
        let bag = Bag::open(path)?;
        let topics: Vec<String> = MAPS
            .iter()
            .map(|m| m.split('=').next().unwrap_or("").to_string())
            .collect();
        bytes = 0;
        bag.for_each(&|c| topics.contains(&c.topic), &mut |m| {
            bytes += m.data.len();
            Ok(())
        })?;
        read.push(t.elapsed().as_secs_f64());

        let t = Instant::now();
        let ep = read_episode(path, &cfg)?;
        decode.push(t.elapsed().as_secs_f64());
        frames = ep.len;
        drop(ep);
    }
    let tmp = tempfile::tempdir()?;
    let t = Instant::now();
    import(path, &tmp.path().join("out"), &cfg)?;
    full.push(t.elapsed().as_secs_f64());
    let (r, d, f) = (median(read), median(decode), median(full));
    println!(
        "{}: {frames} frames at 30 fps (2 cameras 480x640 JPEG), {:.0} MB of mapped messages; read medians of {runs}",
        path.display(),
        bytes as f64 / 1e6
    );
    println!(
        "  read            {:>8.2} s  {:>8.0} frames/s  {:>6.0} MB/s",
        r,
        frames as f64 / r,
        bytes as f64 / 1e6 / r
    );
    println!(
        "  read + decode   {:>8.2} s  {:>8.0} frames/s",
        d,
        frames as f64 / d
    );
    println!(
        "  end to end (AV1){:>8.2} s  {:>8.0} frames/s",
        f,
        frames as f64 / f
    );
    Ok(())
}
