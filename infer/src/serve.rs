//! `act-infer serve`: a policy behind a websocket speaking openpi's protocol
//! (openpi/serving/websocket_policy_server.py), so the real `openpi-client` drives it unchanged.
//!
//! - On connect the server sends one binary msgpack frame of [`Metadata`]; then each binary frame
//!   from the client is an observation and gets one reply ([`crate::protocol`]).
//! - An invalid observation gets openpi's error: a text frame with the message, then close 1011,
//!   on that connection only. A frame over the limit derived from the policy's inputs is closed
//!   with 1009, past `max_clients` a connection is closed with 1013, and on SIGINT or SIGTERM
//!   in-flight requests finish and every connection is closed with 1001.
//! - `GET /healthz` answers 200; with an API key, a handshake without `Authorization: Api-Key
//!   <key>` gets 401.
//!
//! Connections are tokio tasks; the network runs on inference worker threads that own the policy,
//! fed through a channel, never on the I/O runtime (openpi runs inference on its event loop, so
//! one slow client stalls the rest: openpi issue #717). One request is in flight per connection,
//! so a stalled or vanished client holds up only itself.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, watch};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::error::CapacityError;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::{Error as WsError, Message};
use tracing::{debug, info, warn};

use crate::camera_check::CameraCheck;
use crate::execution::{Chunk, Execution, Executor};
use crate::protocol::{self, Metadata, Reply, ServeMode, Timing};
use crate::{InferError, Observation, Policy};

/// What the workers load.
#[derive(Debug, Clone)]
pub enum Source {
    Checkpoint(PathBuf),
    /// Random weights of a preset's shapes and identity normalization: for benchmarks.
    Preset(act_model::Preset),
}

impl Source {
    fn load(&self, device: &str) -> Result<Policy, InferError> {
        let d = act_model::runtime::device(device)?;
        match self {
            Self::Checkpoint(dir) => Policy::load(dir, &d),
            Self::Preset(p) => {
                let (c, cams, _) = p.config();
                Policy::random(c, cams, &d, true)
            }
        }
    }

    fn describe(&self) -> String {
        match self {
            Self::Checkpoint(dir) => dir.display().to_string(),
            Self::Preset(p) => format!("{} (random weights)", p.config().2),
        }
    }
}

#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub source: Source,
    pub host: String,
    /// 0 picks a free port (printed on stdout).
    pub port: u16,
    pub device: String,
    pub mode: ServeMode,
    /// Step mode: LeRobot's temporal ensembling with this coefficient.
    pub ensemble: Option<f64>,
    /// Step mode: the guide's blended re-query loop, (query_freq, temperature).
    pub blend: Option<(usize, f64)>,
    /// Step mode, action queue: steps executed per chunk (the checkpoint's when None).
    pub n_action_steps: Option<usize>,
    pub api_key: Option<String>,
    pub max_clients: usize,
    /// Inference workers, each with its own copy of the policy.
    pub workers: usize,
    /// A connection silent this long is closed (1000); None keeps it.
    pub idle_timeout: Option<Duration>,
    pub max_frame_pixels: usize,
    /// Step mode: this many ticks before a connection's executor needs a chunk, the worker runs
    /// the network once on the current observation and discards the result, so the real chunk
    /// runs on a warm CPU (0: never).
    pub warm_ahead: usize,
    /// Step mode with the action queue: when this many actions remain, predict the next chunk
    /// from the current observation in the background and continue from its matching action
    /// when the queue runs out, so no tick waits for the network (0: LeRobot's queue, which
    /// predicts when the queue is empty, on the observation of that tick).
    pub prefetch: usize,
}

fn serve_err(message: impl Into<String>) -> InferError {
    InferError::Serve(message.into())
}

/// The step-mode execution the flags ask for, checked against the checkpoint.
pub fn execution(
    cfg: &ServeConfig,
    chunk_size: usize,
    n_action_steps: usize,
) -> Result<Option<Execution>, InferError> {
    let set = [
        cfg.ensemble.map(|_| "--ensemble"),
        cfg.blend.map(|_| "--query-freq"),
        cfg.n_action_steps.map(|_| "--n-action-steps"),
    ];
    let set: Vec<&str> = set.into_iter().flatten().collect();
    if cfg.mode == ServeMode::Chunk {
        return match set.first() {
            Some(flag) => Err(serve_err(format!(
                "{flag} sets how step mode executes chunks; chunk mode returns whole chunks (add --mode step)"
            ))),
            None => Ok(None),
        };
    }
    if set.len() > 1 {
        return Err(serve_err(format!(
            "{} choose different executions; give one",
            set.join(" and ")
        )));
    }
    let e = match (cfg.ensemble, cfg.blend) {
        (Some(coeff), _) => Execution::Ensemble { coeff },
        (_, Some((query_freq, temperature))) => Execution::Blend {
            query_freq,
            temperature,
        },
        _ => Execution::Queue {
            n_action_steps: cfg.n_action_steps.unwrap_or(n_action_steps),
        },
    };
    e.check(chunk_size)?;
    if cfg.prefetch > 0 {
        match e {
            Execution::Queue { n_action_steps }
                if cfg.prefetch < n_action_steps && cfg.prefetch + 1 < chunk_size => {}
            Execution::Queue { n_action_steps } => {
                return Err(serve_err(format!(
                    "--prefetch {} must be below n_action_steps {n_action_steps} (and chunk_size {chunk_size} - 1)",
                    cfg.prefetch
                )));
            }
            _ => {
                return Err(serve_err(
                    "--prefetch applies to the action queue (not --ensemble or --query-freq)",
                ));
            }
        }
    }
    Ok(Some(e))
}

struct Job {
    obs: Observation,
    queued: Instant,
    /// None for a warming run, whose result is discarded.
    reply: Option<oneshot::Sender<Result<(Chunk, Timing), String>>>,
}

/// Starts the inference workers, each loading the checkpoint on its own thread and warming up;
/// returns the job channel and the first worker's policy description.
fn start_workers(
    cfg: &ServeConfig,
) -> Result<
    (
        crossbeam_channel::Sender<Job>,
        act_model::ActConfig,
        crate::checkpoint::CameraShapes,
        CameraCheck,
    ),
    InferError,
> {
    let (jobs, rx) = crossbeam_channel::unbounded::<Job>();
    let mut described = None;
    for i in 0..cfg.workers.max(1) {
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let rx = rx.clone();
        let (source, dev) = (cfg.source.clone(), cfg.device.clone());
        std::thread::Builder::new()
            .name(format!("infer-worker-{i}"))
            .spawn(move || {
                let policy = match source.load(&dev) {
                    Ok(p) => p,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                // The first forward pays one-time costs (position embeddings, scratch): not a client.
                let warm = policy.predict_chunk(&crate::bench::observation(&policy));
                let _ = ready_tx.send(warm.map(|_| {
                    (
                        policy.config.clone(),
                        policy.cameras().clone(),
                        CameraCheck::for_policy(&policy),
                    )
                }));
                for job in rx.iter() {
                    let waited = job.queued.elapsed();
                    let t = Instant::now();
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        policy.predict_chunk(&job.obs)
                    }));
                    let timing = Timing {
                        infer_ms: ms(t.elapsed()),
                        queue_ms: ms(waited),
                        ..Timing::default()
                    };
                    let r = match r {
                        Ok(Ok(chunk)) => Ok((chunk, timing)),
                        Ok(Err(e)) => Err(e.to_string()),
                        Err(_) => {
                            Err("the policy failed on this observation (internal error)".into())
                        }
                    };
                    if let Some(reply) = job.reply {
                        let _ = reply.send(r);
                    }
                }
            })
            .map_err(|e| serve_err(format!("starting an inference worker: {e}")))?;
        let d = ready_rx
            .recv()
            .map_err(|_| serve_err("an inference worker died while loading"))??;
        described.get_or_insert(d);
    }
    let (config, cameras, check) = described.ok_or_else(|| serve_err("no inference worker"))?;
    Ok((jobs, config, cameras, check))
}

async fn wait(rx: Pending) -> Result<(Chunk, Timing), String> {
    rx.await
        .map_err(|_| "the inference worker dropped the request".to_string())?
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

struct Shared {
    meta: Metadata,
    metadata_frame: Vec<u8>,
    jobs: crossbeam_channel::Sender<Job>,
    api_key: Option<String>,
    max_clients: usize,
    clients: AtomicUsize,
    idle_timeout: Option<Duration>,
    warm_ahead: usize,
    prefetch: usize,
    /// The frame checks each connection starts from.
    camera_check: CameraCheck,
}

type Pending = oneshot::Receiver<Result<(Chunk, Timing), String>>;

impl Shared {
    /// Queues `obs` for an inference worker; the receiver gets the chunk.
    fn submit(&self, obs: Observation) -> Result<Pending, String> {
        let (tx, rx) = oneshot::channel();
        self.jobs
            .send(Job {
                obs,
                queued: Instant::now(),
                reply: Some(tx),
            })
            .map_err(|_| "the inference workers have stopped".to_string())?;
        Ok(rx)
    }

    async fn infer(&self, obs: Observation) -> Result<(Chunk, Timing), String> {
        wait(self.submit(obs)?).await
    }

    /// Queues a warming run (see [`ServeConfig::warm_ahead`]); nobody waits for it.
    fn warm(&self, obs: Observation) {
        let _ = self.jobs.send(Job {
            obs,
            queued: Instant::now(),
            reply: None,
        });
    }
}

/// Runs the server until SIGINT or SIGTERM; `on_listening` gets the bound address first.
pub fn run(cfg: ServeConfig, on_listening: impl FnOnce(SocketAddr)) -> Result<(), InferError> {
    let (jobs, config, cameras, camera_check) = start_workers(&cfg)?;
    let execution = execution(&cfg, config.chunk_size, config.n_action_steps)?;
    let f = &config.features;
    let meta = Metadata {
        version: env!("CARGO_PKG_VERSION").into(),
        checkpoint: cfg.source.describe(),
        mode: cfg.mode,
        execution,
        chunk_size: config.chunk_size,
        n_action_steps: match execution {
            Some(Execution::Queue { n_action_steps }) => n_action_steps,
            Some(_) => 1,
            None => config.n_action_steps,
        },
        action_dim: f.action_dim,
        state_dim: f.state_dim,
        env_state_dim: f.env_state_dim,
        max_message_bytes: protocol::message_limit(
            f.state_dim,
            f.env_state_dim,
            &cameras,
            cfg.max_frame_pixels,
        ),
        cameras,
        max_frame_pixels: cfg.max_frame_pixels,
        prefetch: cfg.prefetch,
    };
    let shared = Arc::new(Shared {
        metadata_frame: crate::wire::encode(&meta.to_value()),
        meta,
        jobs,
        api_key: cfg.api_key.clone(),
        max_clients: cfg.max_clients.max(1),
        clients: AtomicUsize::new(0),
        idle_timeout: cfg.idle_timeout,
        warm_ahead: cfg.warm_ahead,
        prefetch: cfg.prefetch,
        camera_check,
    });
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("serve-io")
        .enable_all()
        .build()
        .map_err(|e| serve_err(format!("starting the I/O runtime: {e}")))?;
    rt.block_on(accept_loop(cfg, shared, on_listening))
}

async fn accept_loop(
    cfg: ServeConfig,
    shared: Arc<Shared>,
    on_listening: impl FnOnce(SocketAddr),
) -> Result<(), InferError> {
    let listener = TcpListener::bind((cfg.host.as_str(), cfg.port))
        .await
        .map_err(|e| serve_err(format!("binding {}:{}: {e}", cfg.host, cfg.port)))?;
    let addr = listener
        .local_addr()
        .map_err(|e| serve_err(e.to_string()))?;
    let m = &shared.meta;
    info!(
        "serving {} in {} mode on ws://{addr} ({} workers, at most {} clients, frames up to {} bytes)",
        m.checkpoint,
        m.mode.name(),
        cfg.workers.max(1),
        shared.max_clients,
        m.max_message_bytes
    );
    on_listening(addr);
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .map_err(|e| serve_err(format!("installing the SIGTERM handler: {e}")))?;
    let mut tasks = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            r = listener.accept() => match r {
                Ok((stream, peer)) => {
                    let _ = stream.set_nodelay(true);
                    tasks.spawn(connection(stream, peer, shared.clone(), stop_rx.clone()));
                }
                Err(e) => warn!("accept: {e}"),
            },
            Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
            _ = tokio::signal::ctrl_c() => { info!("SIGINT: finishing in-flight requests"); break }
            _ = term.recv() => { info!("SIGTERM: finishing in-flight requests"); break }
        }
    }
    drop(listener);
    let _ = stop_tx.send(true);
    let drained = tokio::time::timeout(Duration::from_secs(30), async {
        while tasks.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        warn!("connections still open after 30 s; exiting");
    }
    info!("stopped");
    Ok(())
}

/// A TCP stream whose first bytes (the HTTP request head, read to route it) are replayed.
struct Replayed {
    head: Vec<u8>,
    pos: usize,
    inner: TcpStream,
}

impl AsyncRead for Replayed {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        if self.pos < self.head.len() {
            let n = buf.remaining().min(self.head.len() - self.pos);
            let start = self.pos;
            buf.put_slice(&self.head[start..start + n]);
            self.pos += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Replayed {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

const MAX_HEAD: usize = 16 * 1024;

/// Reads the HTTP request head (through the blank line); what follows it stays in the buffer.
async fn read_head(stream: &mut TcpStream) -> std::io::Result<Vec<u8>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Err(std::io::ErrorKind::UnexpectedEof.into());
        }
        buf.extend_from_slice(&chunk[..n]);
        if buf.windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(buf);
        }
        if buf.len() > MAX_HEAD {
            return Err(std::io::Error::other("request head over 16 KiB"));
        }
    }
}

fn http_response(status: &str, body: &str, extra: &str) -> Vec<u8> {
    format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n{extra}\r\n{body}",
        body.len()
    )
    .into_bytes()
}

/// Equal in time whatever the first difference (the key is a secret).
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

/// Routes one TCP connection: `/healthz`, the API key, then the websocket session.
async fn connection(
    mut stream: TcpStream,
    peer: SocketAddr,
    shared: Arc<Shared>,
    stop: watch::Receiver<bool>,
) {
    let head = match tokio::time::timeout(Duration::from_secs(10), read_head(&mut stream)).await {
        Ok(Ok(h)) => h,
        Ok(Err(e)) => {
            debug!("{peer}: no request head: {e}");
            return;
        }
        Err(_) => {
            debug!("{peer}: no request head within 10 s");
            return;
        }
    };
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    let refusal = match req.parse(&head) {
        Ok(httparse::Status::Complete(_)) => {
            let header = |name: &str| {
                req.headers
                    .iter()
                    .find(|h| h.name.eq_ignore_ascii_case(name))
                    .map(|h| h.value)
            };
            let path = req.path.unwrap_or("/").split('?').next().unwrap_or("/");
            let upgrade = header("upgrade").is_some_and(|v| v.eq_ignore_ascii_case(b"websocket"));
            if path == "/healthz" {
                Some(http_response("200 OK", "OK\n", ""))
            } else if let Some(key) = &shared.api_key
                && !header("authorization")
                    .and_then(|v| v.strip_prefix(b"Api-Key "))
                    .is_some_and(|v| same_secret(v.trim_ascii(), key.as_bytes()))
            {
                warn!("{peer}: refused: missing or wrong API key");
                Some(http_response(
                    "401 Unauthorized",
                    "missing or wrong API key: send `Authorization: Api-Key <key>`\n",
                    "WWW-Authenticate: Api-Key\r\n",
                ))
            } else if !upgrade {
                Some(http_response(
                    "426 Upgrade Required",
                    "act-infer serve speaks openpi's websocket protocol; GET /healthz for health\n",
                    "Upgrade: websocket\r\n",
                ))
            } else {
                None
            }
        }
        _ => Some(http_response(
            "400 Bad Request",
            "malformed HTTP request\n",
            "",
        )),
    };
    if let Some(r) = refusal {
        let _ = stream.write_all(&r).await;
        let _ = stream.shutdown().await;
        return;
    }
    let limit = shared.meta.max_message_bytes;
    let config = WebSocketConfig::default()
        .max_message_size(Some(limit))
        .max_frame_size(Some(limit));
    let replayed = Replayed {
        head,
        pos: 0,
        inner: stream,
    };
    let mut ws = match tokio_tungstenite::accept_async_with_config(replayed, Some(config)).await {
        Ok(ws) => ws,
        Err(e) => {
            debug!("{peer}: websocket handshake failed: {e}");
            return;
        }
    };
    let taken = shared.clients.fetch_add(1, Ordering::SeqCst);
    let _slot = Slot(&shared.clients);
    if taken >= shared.max_clients {
        warn!(
            "{peer}: refused: {taken} clients connected (--max-clients {})",
            shared.max_clients
        );
        let reason = format!(
            "server full: {} clients connected, --max-clients {}",
            taken, shared.max_clients
        );
        close(&mut ws, CloseCode::Again, &reason).await;
        return;
    }
    info!("{peer}: connected ({} clients)", taken + 1);
    session(&mut ws, peer, &shared, stop).await;
    info!("{peer}: disconnected");
}

struct Slot<'a>(&'a AtomicUsize);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

type Ws = WebSocketStream<Replayed>;

const SEND_TIMEOUT: Duration = Duration::from_secs(10);

/// Sends a close frame and waits briefly for the peer's.
async fn close(ws: &mut Ws, code: CloseCode, reason: &str) {
    // A close reason is at most 123 bytes.
    let mut end = reason.len().min(123);
    while !reason.is_char_boundary(end) {
        end -= 1;
    }
    let frame = CloseFrame {
        code,
        reason: reason[..end].to_string().into(),
    };
    let _ = tokio::time::timeout(SEND_TIMEOUT, ws.close(Some(frame))).await;
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        while let Some(Ok(_)) = ws.next().await {}
    })
    .await;
}

/// openpi's error: the message as a text frame, then close 1011.
async fn fail(ws: &mut Ws, peer: SocketAddr, message: &str) {
    warn!("{peer}: {message}");
    let _ = tokio::time::timeout(
        SEND_TIMEOUT,
        ws.send(Message::Text(message.to_string().into())),
    )
    .await;
    close(
        ws,
        CloseCode::Error,
        "invalid request; the previous text frame says why",
    )
    .await;
}

async fn send(ws: &mut Ws, bytes: Vec<u8>) -> bool {
    let sent = tokio::time::timeout(SEND_TIMEOUT, ws.send(Message::Binary(bytes.into()))).await;
    matches!(sent, Ok(Ok(())))
}

async fn session(ws: &mut Ws, peer: SocketAddr, shared: &Shared, mut stop: watch::Receiver<bool>) {
    if !send(ws, shared.metadata_frame.clone()).await {
        return;
    }
    let mut executor = shared.meta.execution.map(|e| Step {
        executor: Executor::new(e, shared.meta.chunk_size),
        prefetched: None,
    });
    let mut prev_total = None;
    let mut camera_check = shared.camera_check.clone();
    loop {
        if *stop.borrow() {
            close(ws, CloseCode::Away, "server shutting down").await;
            return;
        }
        let idle = async {
            match shared.idle_timeout {
                Some(d) => tokio::time::sleep(d).await,
                None => std::future::pending().await,
            }
        };
        let next = tokio::select! {
            m = ws.next() => m,
            _ = stop.changed() => {
                close(ws, CloseCode::Away, "server shutting down").await;
                return;
            }
            _ = idle => {
                let reason = format!("idle for {} s", shared.idle_timeout.map_or(0, |d| d.as_secs()));
                close(ws, CloseCode::Normal, &reason).await;
                return;
            }
        };
        let frame = match next {
            None => return,
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                fail(
                    ws,
                    peer,
                    "expected binary msgpack frames (openpi's protocol); got a text frame",
                )
                .await;
                return;
            }
            Some(Ok(Message::Close(_))) => {
                // tungstenite has queued the close reply: send it.
                let _ = tokio::time::timeout(SEND_TIMEOUT, ws.flush()).await;
                return;
            }
            Some(Ok(_)) => continue,
            Some(Err(WsError::Capacity(CapacityError::MessageTooLong { size, max_size }))) => {
                warn!("{peer}: a message of {size} bytes, over the limit of {max_size}");
                let reason =
                    format!("message of {size} bytes exceeds this policy's limit of {max_size}");
                close(ws, CloseCode::Size, &reason).await;
                return;
            }
            Some(Err(e)) => {
                debug!("{peer}: {e}");
                return;
            }
        };
        let start = Instant::now();
        let checks = (&mut camera_check, peer);
        match respond(&frame, shared, executor.as_mut(), prev_total, checks).await {
            Ok(reply) => {
                if !send(ws, reply).await {
                    return;
                }
                prev_total = Some(ms(start.elapsed()));
            }
            Err(message) => {
                fail(ws, peer, &message).await;
                return;
            }
        }
    }
}

/// A step-mode connection's state: its executor, and the chunk being predicted ahead
/// ([`ServeConfig::prefetch`]).
struct Step {
    executor: Executor,
    prefetched: Option<Pending>,
}

/// One request: decode, check, infer (or step the connection's executor), encode the reply.
async fn respond(
    frame: &[u8],
    shared: &Shared,
    step: Option<&mut Step>,
    prev_total_ms: Option<f64>,
    (camera_check, peer): (&mut CameraCheck, SocketAddr),
) -> Result<Vec<u8>, String> {
    let t0 = Instant::now();
    let req = protocol::decode_request(frame, &shared.meta)?;
    let warnings = match &req.observation {
        Some(obs) => camera_check.observe(obs),
        None => Vec::new(),
    };
    for w in &warnings {
        warn!("{peer}: {w}");
    }
    let decode_ms = ms(t0.elapsed());
    let mut timing = Timing::default();
    let reply = match (step, req.observation) {
        (None, None) => Reply::Reset,
        (None, Some(obs)) => {
            let (chunk, t) = shared.infer(obs).await?;
            timing = t;
            Reply::Chunk(chunk)
        }
        (Some(st), obs) => {
            if req.reset {
                st.executor.reset();
                st.prefetched = None;
            }
            let ex = &mut st.executor;
            match obs {
                None => Reply::Reset,
                Some(obs) => {
                    // The observation goes to the network now, or stays for a prefetch or a
                    // warming run after the step (a camera frame is not copied for nothing).
                    let mut obs = Some(obs);
                    let chunk = match (ex.needs_chunk(), st.prefetched.take()) {
                        (false, p) => {
                            st.prefetched = p;
                            None
                        }
                        // Predicted `prefetch + 1` ticks ago: this tick is its action there.
                        (true, Some(p)) => {
                            let (chunk, t) = wait(p).await?;
                            timing = t;
                            Some(chunk.into_iter().skip(shared.prefetch + 1).collect())
                        }
                        (true, None) => {
                            let input = match shared.prefetch {
                                0 => obs.take(),
                                _ => obs.clone(),
                            };
                            let input = input.ok_or("no observation")?;
                            let (chunk, t) = shared.infer(input).await?;
                            timing = t;
                            Some(chunk)
                        }
                    };
                    let inferred = chunk.is_some();
                    let a = ex.step(chunk).ok_or("no action for this step")?;
                    let coming = ex.ticks_until_chunk();
                    if let Some(obs) = obs {
                        if shared.prefetch > 0 {
                            if st.prefetched.is_none() && coming == shared.prefetch {
                                st.prefetched = Some(shared.submit(obs)?);
                            }
                        } else if !inferred && coming + 1 == shared.warm_ahead {
                            // A CPU idle for the queue's length runs the next chunk up to twice
                            // as slow (examples/time_idle_chunk.rs): warm it a few ticks ahead.
                            // A tick that ran the network needs no warming.
                            shared.warm(obs);
                        }
                    }
                    Reply::Action(a, inferred)
                }
            }
        }
    };
    timing.decode_ms = decode_ms;
    timing.prev_total_ms = prev_total_ms;
    timing.total_ms = ms(t0.elapsed());
    Ok(protocol::encode_reply(&reply, timing, &warnings))
}
