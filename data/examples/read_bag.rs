//! Reads one bag onto a clock without writing a dataset, and says how long it took: for
//! profiling the read stage of `act-data convert --from rosbag`.
//!
//!     cargo run -p act-data --example read_bag -- BAG FPS --map TOPIC=FEATURE ...

use std::time::Instant;

use act_data::rosbag::{ImportConfig, parse_map, read_episode};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(bag), Some(fps)) = (args.first(), args.get(1)) else {
        anyhow::bail!("usage: read_bag BAG FPS --map TOPIC=FEATURE ...");
    };
    let maps = args[2..]
        .iter()
        .filter(|a| *a != "--map")
        .map(|m| parse_map(m))
        .collect::<Result<Vec<_>, _>>()
        .map_err(anyhow::Error::msg)?;
    let cfg = ImportConfig::new(fps.parse()?, maps);
    let t = Instant::now();
    let ep = read_episode(std::path::Path::new(bag), &cfg)?;
    println!("{} frames in {:.2} s", ep.len, t.elapsed().as_secs_f64());
    Ok(())
}
