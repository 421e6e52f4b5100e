//! The dataset card (README.md) every dataset act-rs writes carries: what it holds, its
//! normalization statistics, the audit summary, the chunking a trainer will use, and how to load
//! it with act-rs and with LeRobot.

use std::fmt::Write as _;

use crate::audit::AuditReport;
use crate::chunk::ChunkConfig;
use crate::info::DatasetInfo;
use crate::stats::DatasetStats;

fn fmt_vec(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.4}")).collect();
    if parts.len() > 8 {
        format!("[{}, … ({} values)]", parts[..8].join(", "), parts.len())
    } else {
        format!("[{}]", parts.join(", "))
    }
}

pub fn render(
    info: &DatasetInfo,
    stats: &DatasetStats,
    audit: &AuditReport,
    chunk: &ChunkConfig,
    tasks: &[String],
    notes: &[String],
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "---\nlicense: other\ntags: [LeRobot, act-rs, robotics]\n---\n"
    );
    let _ = writeln!(s, "# Dataset card\n");
    let _ = writeln!(
        s,
        "Written by act-rs (act-data {}) in the LeRobot {} format.\n",
        env!("CARGO_PKG_VERSION"),
        info.codebase_version
    );
    if !notes.is_empty() {
        let _ = writeln!(s, "## Processing\n");
        for n in notes {
            let _ = writeln!(s, "- {n}");
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s, "## Contents\n");
    let _ = writeln!(s, "| | |\n|---|---|");
    let _ = writeln!(
        s,
        "| robot | {} |",
        info.robot_type.as_deref().unwrap_or("unknown")
    );
    let _ = writeln!(s, "| episodes | {} |", info.total_episodes);
    let _ = writeln!(s, "| frames | {} |", info.total_frames);
    let _ = writeln!(s, "| fps | {} |", info.fps);
    let _ = writeln!(
        s,
        "| duration | {:.1} s |",
        info.total_frames as f64 / info.fps
    );
    let _ = writeln!(
        s,
        "| tasks | {} |\n",
        tasks
            .iter()
            .map(|t| format!("\"{t}\""))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(s, "| feature | dtype | shape |\n|---|---|---|");
    for (k, f) in &info.features {
        let _ = writeln!(
            s,
            "| `{k}` | {} | {:?} |",
            format!("{:?}", f.dtype).to_lowercase(),
            f.shape
        );
    }
    let _ = writeln!(s, "\n## Normalization statistics\n");
    let _ = writeln!(
        s,
        "Global over all frames (cameras: per channel in [0, 1] over LeRobot's frame sample); full values in `meta/stats.json`.\n"
    );
    let _ = writeln!(
        s,
        "| feature | mean | std | min | max |\n|---|---|---|---|---|"
    );
    for (k, f) in &stats.0 {
        if crate::info::DEFAULT_FEATURES.contains(&k.as_str()) {
            continue;
        }
        let _ = writeln!(
            s,
            "| `{k}` | {} | {} | {} | {} |",
            fmt_vec(&f.mean),
            fmt_vec(&f.std),
            fmt_vec(&f.min),
            fmt_vec(&f.max)
        );
    }
    let _ = writeln!(s, "\n## Temporal audit\n");
    let flagged = audit
        .episodes
        .iter()
        .filter(|a| !a.flags.is_empty())
        .count();
    let _ = writeln!(
        s,
        "{flagged} of {} episodes flagged ({:.1}%) against {} Hz; mean interval {:.3} ms. Rules: interval std > 10% of the mean (jitter), an interval skipping a frame (gap), frame count > 5% off (count), effective frequency > 5% off (drift). Rerun with `act-data audit`.\n",
        audit.episodes.len(),
        audit.flagged_fraction * 100.0,
        audit.expected_fps,
        audit.mean_interval_s * 1e3
    );
    for a in audit.episodes.iter().filter(|a| !a.flags.is_empty()) {
        let flags: Vec<String> = a
            .flags
            .iter()
            .map(|f| format!("{f:?}").to_lowercase())
            .collect();
        let _ = writeln!(s, "- episode {}: {}", a.episode_index, flags.join(", "));
    }
    for g in &audit.source_gaps {
        let _ = writeln!(s, "- {g}");
    }
    let _ = writeln!(s, "\n## Chunking\n");
    let _ = writeln!(
        s,
        "For ACT: `chunk_size = {}`, `n_obs_steps = {}`. Sample t holds the observation at t and the actions t .. t+{}; indices past the episode end repeat the last action and are marked in `action_is_pad` (LeRobot's rule). At {} fps one chunk spans {:.2} s.\n",
        chunk.chunk_size,
        chunk.n_obs_steps,
        chunk.chunk_size.saturating_sub(1),
        info.fps,
        chunk.chunk_size as f64 / info.fps
    );
    let _ = writeln!(s, "## Loading\n");
    let _ = writeln!(
        s,
        "act-rs:\n\n```rust\nlet ds = act_data::LeRobotDataset::open(\"path/to/dataset\")?;\nlet cfg = act_data::chunk::ChunkConfig {{ chunk_size: {}, n_obs_steps: {} }};\nlet frames = act_data::sample::DirectFrames::new(&ds, None);\nlet sample = act_data::sample::build_sample(&ds, &frames, 0, &cfg)?;\n```\n",
        chunk.chunk_size, chunk.n_obs_steps
    );
    let _ = writeln!(
        s,
        "```bash\nact-data info path/to/dataset\nact-data sample path/to/dataset --index 0 --chunk-size {} --out sample.safetensors\n```\n",
        chunk.chunk_size
    );
    let _ = writeln!(
        s,
        "LeRobot:\n\n```python\nfrom lerobot.datasets.lerobot_dataset import LeRobotDataset\n\nds = LeRobotDataset(\"local/dataset\", root=\"path/to/dataset\",\n                    delta_timestamps={{\"action\": [i / {} for i in range({})]}})\nitem = ds[0]  # item[\"action\"]: [{}, D], item[\"action_is_pad\"]: [{}]\n```",
        info.fps, chunk.chunk_size, chunk.chunk_size, chunk.chunk_size
    );
    s
}
