//! Video through the `ffmpeg` program: decode frames of an mp4 (AV1 or H.264) to RGB24, and encode
//! frames to mp4 the way LeRobot does (AV1, yuv420p, g=2, crf 30).

use std::io::{Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};

use crate::error::{DataError, Result};

fn ffmpeg() -> Command {
    let mut c = Command::new(std::env::var_os("ACT_FFMPEG").unwrap_or_else(|| "ffmpeg".into()));
    c.args(["-hide_banner", "-nostdin", "-loglevel", "error"]);
    c
}

fn spawn_err(path: &Path, e: std::io::Error) -> DataError {
    DataError::Video {
        path: path.to_path_buf(),
        message: format!("cannot run ffmpeg ({e}); install it (Debian: apt-get install ffmpeg)"),
    }
}

/// Decodes `n_frames` frames starting at the frame whose timestamp is `start_s`, scaled to
/// `height` x `width` (the source size means no scaling), as packed RGB24.
///
/// Frames are picked by timestamp exactly as LeRobot does: the seek goes half a frame early so the
/// first frame kept is the one nearest `start_s`.
pub fn decode_frames(
    path: &Path,
    start_s: f64,
    n_frames: usize,
    fps: f64,
    size: (usize, usize),
    source_size: (usize, usize),
) -> Result<Vec<u8>> {
    let (h, w) = size;
    let mut cmd = ffmpeg();
    let seek = (start_s - 0.5 / fps).max(0.0);
    if seek > 0.0 {
        cmd.args(["-ss", &format!("{seek:.6}")]);
    }
    cmd.arg("-i").arg(path);
    cmd.args([
        "-frames:v",
        &n_frames.to_string(),
        "-fps_mode",
        "passthrough",
    ]);
    if size != source_size {
        cmd.args(["-vf", &format!("scale={w}:{h}:flags=area")]);
    }
    cmd.args(["-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"]);
    let out = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| spawn_err(path, e))?;
    if !out.status.success() {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            message: format!(
                "ffmpeg failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        });
    }
    let frame = h * w * 3;
    if out.stdout.len() != n_frames * frame {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            message: format!(
                "expected {n_frames} frames of {w}x{h} from t={start_s:.4}s, got {} bytes ({} frames)",
                out.stdout.len(),
                out.stdout.len() as f64 / frame as f64
            ),
        });
    }
    Ok(out.stdout)
}

/// Video codec for written datasets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Codec {
    /// AV1, LeRobot's default.
    #[default]
    Av1,
    H264,
}

impl Codec {
    pub fn info_name(self) -> &'static str {
        match self {
            Codec::Av1 => "av1",
            Codec::H264 => "h264",
        }
    }
}

/// Encodes packed RGB24 frames into an mp4 at `path` (written to a temp file, then renamed).
pub fn encode_frames(
    path: &Path,
    frames: &[u8],
    height: usize,
    width: usize,
    fps: f64,
    codec: Codec,
) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let tmp = tempfile::Builder::new()
        .suffix(".mp4")
        .tempfile_in(dir)
        .map_err(|e| DataError::io(dir, e))?;
    let mut cmd = ffmpeg();
    cmd.args(["-y", "-f", "rawvideo", "-pix_fmt", "rgb24"]);
    cmd.args(["-s", &format!("{width}x{height}"), "-r", &format!("{fps}")]);
    cmd.args(["-i", "pipe:0"]);
    match codec {
        // libsvtav1 refuses frames under 64 px high; libaom encodes the same bitstream format.
        Codec::Av1 if height >= 64 && width >= 64 => {
            cmd.args(["-c:v", "libsvtav1", "-g", "2", "-crf", "30"]);
        }
        Codec::Av1 => {
            cmd.args([
                "-c:v",
                "libaom-av1",
                "-cpu-used",
                "8",
                "-g",
                "2",
                "-crf",
                "30",
            ]);
        }
        Codec::H264 => {
            cmd.args(["-c:v", "libx264", "-g", "2", "-crf", "23"]);
        }
    }
    cmd.args(["-pix_fmt", "yuv420p", "-f", "mp4"])
        .arg(tmp.path());
    let mut child = cmd
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| spawn_err(path, e))?;
    let mut stdin = child.stdin.take().ok_or_else(|| DataError::Video {
        path: path.to_path_buf(),
        message: "ffmpeg stdin unavailable".into(),
    })?;
    let mut stderr = child.stderr.take();
    // Drain stderr on a thread so a chatty ffmpeg cannot block on a full pipe.
    let err_thread = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(e) = stderr.as_mut() {
            let _ = e.read_to_string(&mut s);
        }
        s
    });
    let write_res = stdin.write_all(frames);
    drop(stdin);
    let status = child.wait().map_err(|e| spawn_err(path, e))?;
    let err_text = err_thread.join().unwrap_or_default();
    if !status.success() || write_res.is_err() {
        return Err(DataError::Video {
            path: path.to_path_buf(),
            message: format!("ffmpeg encode failed ({status}): {}", err_text.trim()),
        });
    }
    crate::error::readable(tmp.as_file());
    tmp.persist(path)
        .map_err(|e| DataError::io(path, e.error))?;
    Ok(())
}

/// An encoded frame as packed RGB24 with its `(height, width)`. JPEG goes through jpeg-decoder:
/// on the test fixture it is 0.13 levels from TensorFlow's accurate IDCT on average (3 at most),
/// the image crate's decoder 0.39 (4). TFDS itself decodes with TensorFlow's default fast IDCT,
/// 2.5 levels from either on average: a JPEG has no one decoded image.
pub fn decode_rgb(b: &[u8]) -> Result<((usize, usize), Vec<u8>), String> {
    if b.starts_with(&[0xff, 0xd8]) {
        let mut d = jpeg_decoder::Decoder::new(b);
        let pixels = d.decode().map_err(|e| format!("JPEG: {e}"))?;
        let info = d.info().ok_or("JPEG: no frame header")?;
        let size = (usize::from(info.height), usize::from(info.width));
        let rgb = match info.pixel_format {
            jpeg_decoder::PixelFormat::RGB24 => pixels,
            jpeg_decoder::PixelFormat::L8 => pixels.iter().flat_map(|&v| [v, v, v]).collect(),
            other => {
                return Err(format!(
                    "JPEG pixel format {other:?}: expected RGB or grayscale"
                ));
            }
        };
        return Ok((size, rgb));
    }
    let img = image::load_from_memory(b)
        .map_err(|e| e.to_string())?
        .into_rgb8();
    let size = (img.height() as usize, img.width() as usize);
    Ok((size, img.into_raw()))
}

/// Decodes an encoded image (PNG, JPEG) into packed RGB24 of the expected size.
pub fn decode_image(bytes: &[u8], what: &Path) -> Result<(usize, usize, Vec<u8>)> {
    let img = image::load_from_memory(bytes).map_err(|e| DataError::Image {
        path: what.to_path_buf(),
        message: e.to_string(),
    })?;
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    Ok((h as usize, w as usize, rgb.into_raw()))
}

/// Resizes packed RGB24 with a triangle (bilinear, antialiased) filter.
pub fn resize_rgb(src: Vec<u8>, from: (usize, usize), to: (usize, usize)) -> Vec<u8> {
    if from == to {
        return src;
    }
    let img = image::RgbImage::from_raw(from.1 as u32, from.0 as u32, src)
        .expect("buffer size matches the dimensions given");
    image::imageops::resize(
        &img,
        to.1 as u32,
        to.0 as u32,
        image::imageops::FilterType::Triangle,
    )
    .into_raw()
}

/// Encodes packed RGB24 as PNG.
pub fn encode_png(rgb: &[u8], height: usize, width: usize) -> Vec<u8> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(
            rgb,
            width as u32,
            height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .expect("writing PNG to memory cannot fail for a well-sized buffer");
    out
}

/// Concatenates mp4 files of the same codec and size into `out` without re-encoding (ffmpeg's
/// concat demuxer), as LeRobot appends episodes to a video shard.
pub fn concat_mp4(parts: &[std::path::PathBuf], out: &Path) -> Result<()> {
    let dir = out.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    if let [one] = parts {
        return std::fs::copy(one, out)
            .map(|_| ())
            .map_err(|e| DataError::io(out, e));
    }
    let mut list = tempfile::NamedTempFile::new_in(dir).map_err(|e| DataError::io(dir, e))?;
    for p in parts {
        let abs = std::fs::canonicalize(p).map_err(|e| DataError::io(p, e))?;
        writeln!(
            list,
            "file '{}'",
            abs.display().to_string().replace('\'', "'\\''")
        )
        .map_err(|e| DataError::io(out, e))?;
    }
    list.flush().map_err(|e| DataError::io(out, e))?;
    let tmp = tempfile::Builder::new()
        .suffix(".mp4")
        .tempfile_in(dir)
        .map_err(|e| DataError::io(dir, e))?;
    let res = ffmpeg()
        .args(["-y", "-f", "concat", "-safe", "0", "-i"])
        .arg(list.path())
        .args(["-c", "copy", "-f", "mp4"])
        .arg(tmp.path())
        .output()
        .map_err(|e| spawn_err(out, e))?;
    if !res.status.success() {
        return Err(DataError::Video {
            path: out.to_path_buf(),
            message: format!(
                "ffmpeg concat failed: {}",
                String::from_utf8_lossy(&res.stderr).trim()
            ),
        });
    }
    crate::error::readable(tmp.as_file());
    tmp.persist(out).map_err(|e| DataError::io(out, e.error))?;
    Ok(())
}
