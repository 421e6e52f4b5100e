//! `act-infer serve` end to end on loopback: the real openpi-client against LeRobot's recorded
//! actions, every kind of bad input, concurrent load, the client limit, the API key, shutdown.
//! Every server is the real binary on a free port; every loop is bounded in count and time.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use act_infer::policy::Image;
use act_infer::remote;
use act_infer::{Observation, Policy};
use act_model::weights::{read_safetensors_f32, write_safetensors_f32};
use burn::tensor::Device;
use tungstenite::Message;
use tungstenite::protocol::frame::coding::CloseCode;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

struct Server {
    child: Child,
    url: String,
    log: PathBuf,
}

impl Server {
    fn start(checkpoint: &Path, extra: &[&str], log_dir: &Path) -> Server {
        let log = log_dir.join(format!("serve-{}.log", rand_suffix()));
        let mut child = Command::new(env!("CARGO_BIN_EXE_act-infer"))
            .args(["serve", "--port", "0", "--threads", "1", "--checkpoint"])
            .arg(checkpoint)
            .args(extra)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = BufReader::new(stdout).read_line(&mut line);
            let _ = tx.send(line);
        });
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .unwrap_or_default();
        let url = line
            .trim()
            .strip_prefix("listening on ")
            .unwrap_or_else(|| {
                panic!(
                    "server did not start: {line:?}\n{}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                )
            })
            .to_string();
        Server { child, url, log }
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn addr(&self) -> String {
        self.url.trim_start_matches("ws://").to_string()
    }

    fn rss_kb(&self) -> u64 {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        s.lines()
            .find(|l| l.starts_with("VmRSS:"))
            .and_then(|l| l.split_whitespace().nth(1))
            .unwrap()
            .parse()
            .unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn rand_suffix() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos()
}

/// policy_vision with its ResNet-18 regenerated (make_model_fixtures.py's closed form), at the
/// fixture's 48x64 or re-declared at `size` (ACT's weights do not depend on the image size).
fn vision_checkpoint(dir: &Path, size: Option<(usize, usize)>) -> PathBuf {
    let src = fixtures().join("policy_vision");
    let out = dir.join(format!("vision-{}", rand_suffix()));
    std::fs::create_dir_all(&out).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, out.join(p.file_name().unwrap())).unwrap();
    }
    let (config, _) = act_infer::checkpoint::read_config(&out.join("config.json")).unwrap();
    let model = act_model::Act::new(&config, &Device::flex()).unwrap();
    let mut names: Vec<(String, Vec<usize>)> = model
        .lerobot_state_dict()
        .into_iter()
        .filter(|(k, _)| k.starts_with("model.backbone."))
        .map(|(k, (s, _))| (k, s))
        .collect();
    names.sort();
    let mut all = read_safetensors_f32(&out.join("model.safetensors")).unwrap();
    for (k, (name, shape)) in names.into_iter().enumerate() {
        let v = act_model::weights::fixture_backbone_value(&name, &shape, k);
        all.insert(name, (shape, v));
    }
    write_safetensors_f32(&out.join("model.safetensors"), &all, None).unwrap();
    if let Some((h, w)) = size {
        let p = out.join("config.json");
        let mut c: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        c["input_features"]["observation.images.top"]["shape"] = serde_json::json!([3, h, w]);
        std::fs::write(&p, serde_json::to_string_pretty(&c).unwrap()).unwrap();
    }
    out
}

fn client_python() -> PathBuf {
    let p = std::env::var_os("ACT_CLIENT_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".client-venv/bin/python"));
    assert!(
        p.exists(),
        "{} is missing: run infer/setup-client.sh",
        p.display()
    );
    p
}

fn openpi_check(url: &str, case: &str, encoding: &str) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/client/openpi_check.py");
    let out = Command::new(client_python())
        .arg(&script)
        .args([url, case, encoding])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{case} {encoding}: {text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    eprintln!("{r}");
    assert!(r["max_abs_diff"].as_f64().unwrap() <= 1e-4, "{r}");
}

#[test]
fn openpi_client_matches_lerobot_state_only() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let s = Server::start(&ckpt, &[], tmp.path());
    openpi_check(&s.url, "state-chunk", "none");
    let s = Server::start(&ckpt, &["--mode", "step", "--ensemble", "0.01"], tmp.path());
    openpi_check(&s.url, "state-step-ensemble", "none");
    let s = Server::start(&ckpt, &["--mode", "step"], tmp.path());
    openpi_check(&s.url, "state-step-queue", "none");
}

#[test]
fn openpi_client_matches_lerobot_with_a_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = vision_checkpoint(tmp.path(), None);
    let s = Server::start(&ckpt, &[], tmp.path());
    openpi_check(&s.url, "vision-chunk", "uint8");
    openpi_check(&s.url, "vision-chunk", "float32");
    let s = Server::start(&ckpt, &["--mode", "step", "--ensemble", "0.01"], tmp.path());
    openpi_check(&s.url, "vision-step-ensemble", "uint8");
    openpi_check(&s.url, "vision-step-ensemble", "float32");
}

/// A deterministic state-only observation (state 14, environment state 7), distinct per `k`.
fn state_obs(k: usize) -> Observation {
    let v = |n: usize, o: usize| {
        (0..n)
            .map(|i| (((i * 37 + k * 11 + o) % 23) as f32 / 23.0 - 0.5) * 2.0)
            .collect()
    };
    Observation {
        state: Some(v(14, 1)),
        env_state: Some(v(7, 5)),
        images: BTreeMap::new(),
    }
}

fn camera_obs(k: usize, h: usize, w: usize) -> Observation {
    let rgb = (0..h * w * 3)
        .map(|i| ((i * 7 + k * 13) % 251) as u8)
        .collect();
    Observation {
        state: Some((0..14).map(|i| ((i + k) % 5) as f32 * 0.1).collect()),
        env_state: None,
        images: BTreeMap::from([("observation.images.top".to_string(), Image::rgb8(h, w, rgb))]),
    }
}

fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A good client on its own connection gets the in-process chunk.
fn good_client_works(url: &str, policy: &Policy) {
    let mut c = remote::connect(url, None).unwrap();
    c.set_timeout(Some(Duration::from_secs(30)));
    let obs = state_obs(3);
    let (chunk, _) = c.infer(&obs).unwrap();
    assert!(max_diff(&chunk, &policy.predict_chunk(&obs).unwrap()) <= 1e-6);
}

type RawWs = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

fn raw_connect(url: &str) -> RawWs {
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    }
    match ws.read().unwrap() {
        Message::Binary(_) => {}
        m => panic!("expected the metadata frame, got {m:?}"),
    }
    ws
}

/// The text frame's error (checked to contain `want`), then the close code.
fn error_then_close(ws: &mut RawWs) -> (Option<String>, Option<u16>) {
    let mut text = None;
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        match ws.read() {
            Ok(Message::Text(t)) => text = Some(t.to_string()),
            Ok(Message::Close(f)) => return (text, f.map(|f| u16::from(f.code))),
            Ok(_) => {}
            Err(_) => return (text, None),
        }
    }
    (text, None)
}

fn encode(entries: Vec<(&str, rmpv::Value)>) -> Vec<u8> {
    act_infer::wire::encode(&act_infer::wire::map(entries))
}

fn bad_frames() -> Vec<(&'static str, Message, &'static str)> {
    use act_infer::wire::f32_array;
    let env = || f32_array(&[7], &[0.1; 7]);
    let state = || f32_array(&[14], &[0.1; 14]);
    let mut nan = vec![0.1f32; 14];
    nan[5] = f32::NAN;
    let int_state = rmpv::Value::Map(vec![
        (
            rmpv::Value::Binary(b"__ndarray__".to_vec()),
            rmpv::Value::Boolean(true),
        ),
        (
            rmpv::Value::Binary(b"data".to_vec()),
            rmpv::Value::Binary(vec![0; 14 * 4]),
        ),
        (
            rmpv::Value::Binary(b"dtype".to_vec()),
            rmpv::Value::from("<i4"),
        ),
        (
            rmpv::Value::Binary(b"shape".to_vec()),
            rmpv::Value::Array(vec![rmpv::Value::from(14)]),
        ),
    ]);
    vec![
        (
            "garbage bytes",
            Message::Binary(vec![0xc1, 0xff, 0x00, 0x13].into()),
            "msgpack",
        ),
        (
            "a text frame",
            Message::Text("{\"observation.state\": [0]}".into()),
            "text frame",
        ),
        (
            "msgpack that is not a map",
            Message::Binary(act_infer::wire::encode(&rmpv::Value::Array(vec![1.into()])).into()),
            "expected a map",
        ),
        (
            "a missing key",
            Message::Binary(encode(vec![("observation.state", state())]).into()),
            "lacks `observation.environment_state`",
        ),
        (
            "a wrong shape",
            Message::Binary(
                encode(vec![
                    ("observation.state", f32_array(&[13], &[0.1; 13])),
                    ("observation.environment_state", env()),
                ])
                .into(),
            ),
            "has shape [13], expected [14]",
        ),
        (
            "a wrong dtype",
            Message::Binary(
                encode(vec![
                    ("observation.state", int_state),
                    ("observation.environment_state", env()),
                ])
                .into(),
            ),
            "<i4",
        ),
        (
            "a NaN",
            Message::Binary(
                encode(vec![
                    ("observation.state", f32_array(&[14], &nan)),
                    ("observation.environment_state", env()),
                ])
                .into(),
            ),
            "`observation.state`[5] is NaN",
        ),
    ]
}

#[test]
fn bad_input_gets_an_error_and_others_are_served() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let policy = Policy::load(&ckpt, &Device::flex()).unwrap();
    let mut s = Server::start(&ckpt, &[], tmp.path());
    // A client that connects and never sends stays open through all of it, and so does one
    // stalled in the middle of a frame (a header announcing 1000 bytes, 10 of them sent).
    let mut silent = raw_connect(&s.url);
    let mut stalled = raw_connect(&s.url);
    if let tungstenite::stream::MaybeTlsStream::Plain(t) = stalled.get_mut() {
        let mut frame = vec![0x82, 0x80 | 126, 0x03, 0xe8, 1, 2, 3, 4];
        frame.extend_from_slice(&[0x55; 10]);
        t.write_all(&frame).unwrap();
    }
    for (name, frame, want) in bad_frames() {
        let mut ws = raw_connect(&s.url);
        ws.send(frame).unwrap();
        let (text, code) = error_then_close(&mut ws);
        let text = text.unwrap_or_else(|| panic!("{name}: no error text\n{}", s.log()));
        assert!(text.contains(want), "{name}: {text:?} lacks {want:?}");
        assert_eq!(code, Some(1011), "{name}");
        good_client_works(&s.url, &policy);
        assert!(s.alive(), "{name}: the server died\n{}", s.log());
    }
    // Over the message limit (64 KiB plus the vectors for this policy): 1009.
    let mut ws = raw_connect(&s.url);
    let _ = ws.send(Message::Binary(vec![0x90; 256 * 1024].into()));
    let (_, code) = error_then_close(&mut ws);
    assert_eq!(code, Some(1009));
    good_client_works(&s.url, &policy);
    // A client that disconnects mid-request.
    for _ in 0..3 {
        let mut ws = raw_connect(&s.url);
        ws.send(Message::Binary(
            act_infer::protocol::encode_observation(&state_obs(1), false).into(),
        ))
        .unwrap();
        drop(ws);
    }
    good_client_works(&s.url, &policy);
    // Not a websocket: 426; /healthz: 200.
    assert!(http_get(&s.addr(), "/", "").starts_with("HTTP/1.1 426"));
    assert!(http_get(&s.addr(), "/healthz", "").starts_with("HTTP/1.1 200"));
    silent.send(Message::Ping(Vec::new().into())).unwrap();
    drop(stalled);
    assert!(s.alive(), "{}", s.log());
    assert!(!s.log().contains("panicked"), "{}", s.log());
}

fn http_get(addr: &str, path: &str, extra: &str) -> String {
    let mut t = TcpStream::connect(addr).unwrap();
    t.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        t,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\n{extra}Connection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    let _ = t.read_to_string(&mut out);
    out
}

#[test]
fn api_key_is_required_when_set() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let policy = Policy::load(&ckpt, &Device::flex()).unwrap();
    let s = Server::start(&ckpt, &["--api-key", "s3cret"], tmp.path());
    let upgrade = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    assert!(http_get(&s.addr(), "/", upgrade).starts_with("HTTP/1.1 401"));
    let wrong = format!("{upgrade}Authorization: Api-Key wrong\r\n");
    assert!(http_get(&s.addr(), "/", &wrong).starts_with("HTTP/1.1 401"));
    assert!(remote::connect(&s.url, Some("wrong")).is_err());
    assert!(remote::connect(&s.url, None).is_err());
    let mut c = remote::connect(&s.url, Some("s3cret")).unwrap();
    let obs = state_obs(2);
    let (chunk, _) = c.infer(&obs).unwrap();
    assert!(max_diff(&chunk, &policy.predict_chunk(&obs).unwrap()) <= 1e-6);
    // The health check needs no key.
    assert!(http_get(&s.addr(), "/healthz", "").starts_with("HTTP/1.1 200"));
}

#[test]
fn past_max_clients_a_connection_is_refused_with_a_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let s = Server::start(
        &fixtures().join("policy_state"),
        &["--max-clients", "2"],
        tmp.path(),
    );
    let a = remote::connect(&s.url, None).unwrap();
    let b = remote::connect(&s.url, None).unwrap();
    match remote::connect(&s.url, None) {
        Err(remote::RemoteError::Connect { message, .. }) => {
            panic!("refused at the handshake, not by a close: {message}")
        }
        Err(remote::RemoteError::Closed { code, reason }) => {
            assert_eq!(code, 1013);
            assert!(reason.contains("server full"), "{reason}");
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("a third client was accepted"),
    }
    a.close();
    // The slot frees once the server has seen the close.
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut c = loop {
        match remote::connect(&s.url, None) {
            Ok(c) => break c,
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => panic!("{e}"),
        }
    };
    c.infer(&state_obs(0)).unwrap();
    drop(b);
}

/// `clients` threads each send `requests` observations (ten distinct ones per client, cycled);
/// every reply is the in-process chunk of its own observation. A first round of ten requests a
/// client warms the server up (its connections' buffers, the workers' scratch); returns the
/// server's RSS after it and after the full round.
fn load(
    s: &Server,
    policy: &Policy,
    clients: usize,
    requests: usize,
    obs: impl Fn(usize) -> Observation + Sync,
) -> (u64, u64) {
    let distinct = 10;
    // On one thread, as the server runs (`--threads 1`): computed on two, the chunks differed
    // from the server's by up to 1.4e-6 on an AVX2-only CPU, more than the 1e-6 this test
    // allows; which op rounds differently there is not known (our AVX2 matrix kernel gives the
    // same bits on one thread or two: sgemm's tests).
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let expected: Vec<_> = one_thread.install(|| {
        (0..clients * distinct)
            .map(|k| policy.predict_chunk(&obs(k)).unwrap())
            .collect()
    });
    let round = |requests: usize| {
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..clients)
                .map(|ci| {
                    let (obs, expected, url) = (&obs, &expected, &s.url);
                    scope.spawn(move || {
                        let mut c = remote::connect(url, None).unwrap();
                        c.set_timeout(Some(Duration::from_secs(60)));
                        for r in 0..requests {
                            let k = ci * distinct + r % distinct;
                            let (chunk, _) = c.infer(&obs(k)).unwrap();
                            let d = max_diff(&chunk, &expected[k]);
                            assert!(d <= 1e-6, "client {ci} request {r}: off by {d}");
                        }
                    })
                })
                .collect();
            for h in handles {
                h.join().unwrap();
            }
        })
    };
    round(distinct);
    let rss_warm = s.rss_kb();
    round(requests);
    let rss_after = s.rss_kb();
    eprintln!(
        "{clients} clients x {requests} requests: RSS {rss_warm} kB after warm-up, {rss_after} kB after"
    );
    (rss_warm, rss_after)
}

#[test]
fn concurrent_clients_get_their_own_actions() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let policy = Policy::load(&ckpt, &Device::flex()).unwrap();
    let s = Server::start(&ckpt, &[], tmp.path());
    let (warm, after) = load(&s, &policy, 8, 200, state_obs);
    assert!(
        (after as f64) <= warm as f64 * 1.1,
        "RSS grew from {warm} kB to {after} kB"
    );

    let ckpt = vision_checkpoint(tmp.path(), Some((96, 128)));
    let policy = Policy::load(&ckpt, &Device::flex()).unwrap();
    let s = Server::start(&ckpt, &[], tmp.path());
    // Frames as a camera gives them (480x640), resized by the server.
    let (warm, after) = load(&s, &policy, 2, 50, |k| camera_obs(k, 480, 640));
    assert!(
        (after as f64) <= warm as f64 * 1.1,
        "RSS grew from {warm} kB to {after} kB"
    );
}

#[test]
fn sigterm_finishes_and_closes_with_going_away() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let mut s = Server::start(&ckpt, &["--mode", "step"], tmp.path());
    let mut c = remote::connect(&s.url, None).unwrap();
    c.select_action(&state_obs(0)).unwrap();
    let mut ws = raw_connect(&s.url);
    let status = Command::new("kill")
        .args(["-TERM", &s.child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let (_, code) = error_then_close(&mut ws);
    assert_eq!(code, Some(u16::from(CloseCode::Away)));
    let deadline = Instant::now() + Duration::from_secs(30);
    let code = loop {
        if let Some(st) = s.child.try_wait().unwrap() {
            break st.code();
        }
        assert!(Instant::now() < deadline, "the server did not exit");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(code, Some(0), "{}", s.log());
}

#[test]
fn step_mode_resets_and_keeps_one_executor_per_connection() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let mut local = Policy::load(&ckpt, &Device::flex()).unwrap();
    let s = Server::start(
        &ckpt,
        &["--mode", "step", "--query-freq", "3", "--temperature", "4"],
        tmp.path(),
    );
    local.set_execution(act_infer::Execution::Blend {
        query_freq: 3,
        temperature: 4.0,
    });
    let mut a = remote::connect(&s.url, None).unwrap();
    let mut b = remote::connect(&s.url, None).unwrap();
    for episode in 0..2 {
        a.reset().unwrap();
        b.reset().unwrap();
        local.reset();
        for t in 0..12 {
            let obs = state_obs(episode * 100 + t);
            let want = local.select_action(&obs).unwrap();
            // b interleaves requests on its own connection: a's executor must not see them.
            b.select_action(&state_obs(999)).unwrap();
            let got = a.select_action(&obs).unwrap();
            let d = max_diff(&[got], &[want]);
            assert!(d <= 1e-6, "episode {episode} step {t}: off by {d}");
        }
    }
}

/// `--prefetch 1`: when one action is left, the next chunk is predicted from that tick's
/// observation, and the queue continues from its action two ticks on (checked against a plain
/// transcription of that rule over the in-process chunks).
#[test]
fn prefetch_continues_from_the_chunk_predicted_ahead() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = fixtures().join("policy_state");
    let policy = Policy::load(&ckpt, &Device::flex()).unwrap();
    let s = Server::start(&ckpt, &["--mode", "step", "--prefetch", "1"], tmp.path());
    let mut c = remote::connect(&s.url, None).unwrap();
    assert_eq!(c.metadata().prefetch, 1);
    let (k, n) = (1, policy.config.n_action_steps);
    let mut queue = std::collections::VecDeque::new();
    let mut pending: Option<Vec<Vec<f32>>> = None;
    c.reset().unwrap();
    for t in 0..23 {
        let obs = state_obs(t);
        if queue.is_empty() {
            let chunk = match pending.take() {
                Some(p) => p.into_iter().skip(k + 1).collect(),
                None => policy.predict_chunk(&obs).unwrap(),
            };
            queue.extend(chunk.into_iter().take(n));
        }
        let want = queue.pop_front().unwrap();
        if pending.is_none() && queue.len() == k {
            pending = Some(policy.predict_chunk(&obs).unwrap());
        }
        let got = c.select_action(&obs).unwrap();
        let d = max_diff(&[got], &[want]);
        assert!(d <= 1e-6, "tick {t}: off by {d}");
    }
    // Only with the action queue.
    let out = Command::new(env!("CARGO_BIN_EXE_act-infer"))
        .args([
            "serve",
            "--port",
            "0",
            "--mode",
            "step",
            "--ensemble",
            "0.01",
            "--prefetch",
            "1",
            "--checkpoint",
        ])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--prefetch applies to the action queue")
    );
}

/// The guide's camera mismatch at deployment: frames of another aspect than the checkpoint's get
/// a warning once per connection, in the reply's `warnings` and in the server's log; a new
/// connection is warned again.
#[test]
fn a_distorting_camera_is_warned_once_per_connection() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = vision_checkpoint(tmp.path(), None);
    let s = Server::start(&ckpt, &[], tmp.path());
    let warnings = |ws: &mut RawWs, obs: &Observation| -> Vec<String> {
        ws.send(Message::Binary(
            act_infer::protocol::encode_observation(obs, false).into(),
        ))
        .unwrap();
        let Message::Binary(b) = ws.read().unwrap() else {
            panic!("expected a reply")
        };
        let v = rmpv::decode::read_value(&mut &b[..]).unwrap();
        let m = v.as_map().unwrap();
        m.iter()
            .find(|(k, _)| k.as_str() == Some("warnings"))
            .map(|(_, w)| {
                w.as_array()
                    .unwrap()
                    .iter()
                    .map(|s| s.as_str().unwrap().to_string())
                    .collect()
            })
            .unwrap_or_default()
    };
    // The checkpoint is 48x64 (4:3); these frames are 36x64 (16:9).
    let wide = camera_obs(0, 36, 64);
    for _ in 0..2 {
        let mut ws = raw_connect(&s.url);
        let w = warnings(&mut ws, &wide);
        assert!(w.len() == 1 && w[0].contains("distorts"), "{w:?}");
        assert!(
            warnings(&mut ws, &wide).is_empty(),
            "warned twice on one connection"
        );
        assert!(warnings(&mut ws, &camera_obs(1, 48, 64)).is_empty());
    }
    assert!(s.log().contains("crop or pad"), "{}", s.log());
}
