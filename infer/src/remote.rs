//! The Rust client of `act-infer serve` (or of any server speaking openpi's protocol with ACT's
//! feature names): [`connect`], the server's [`Metadata`], [`RemotePolicy::infer`] for a whole
//! chunk, and [`RemotePolicy::select_action`] / [`RemotePolicy::reset`] for the control loop.
//! Against a step-mode server each tick is one request; against a chunk-mode server the client
//! runs the execution itself ([`RemotePolicy::set_execution`]) and asks only when it needs a chunk.

use std::net::TcpStream;
use std::time::Duration;

use tungstenite::Message;
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::protocol::{WebSocket, WebSocketConfig};

use crate::checkpoint::CameraShapes;
use crate::execution::{Chunk, Execution, Executor};
use crate::protocol::{self, Metadata, Reply, ServeMode, Timing};
use crate::{Controller, InferError, Observation};

#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("{url}: {message}")]
    Connect { url: String, message: String },
    /// The server's text-frame error (openpi sends the reason, then closes with 1011).
    #[error("the server refused the request: {0}")]
    Server(String),
    #[error("the server closed the connection ({code}): {reason}")]
    Closed { code: u16, reason: String },
    #[error("protocol: {0}")]
    Protocol(String),
}

pub struct RemotePolicy {
    ws: WebSocket<TcpStream>,
    meta: Metadata,
    /// The client-side execution, against a chunk-mode server.
    local: Executor,
    url: String,
}

/// Connects to `url` (`ws://host:port`), sending `Authorization: Api-Key <key>` when given one,
/// and reads the metadata frame.
pub fn connect(url: &str, api_key: Option<&str>) -> Result<RemotePolicy, RemoteError> {
    let err = |message: String| RemoteError::Connect {
        url: url.to_string(),
        message,
    };
    let mut request = url
        .into_client_request()
        .map_err(|e| err(format!("not a websocket URL: {e}")))?;
    if let Some(k) = api_key {
        let v = HeaderValue::from_str(&format!("Api-Key {k}"))
            .map_err(|e| err(format!("API key: {e}")))?;
        request.headers_mut().insert("Authorization", v);
    }
    let uri = request.uri();
    let host = uri.host().ok_or_else(|| err("no host".into()))?;
    let port = uri.port_u16().unwrap_or(80);
    if uri.scheme_str() != Some("ws") {
        return Err(err("only ws:// URLs are supported (no TLS)".into()));
    }
    let stream = TcpStream::connect((host.trim_matches(['[', ']']), port))
        .map_err(|e| err(e.to_string()))?;
    let _ = stream.set_nodelay(true);
    let config = WebSocketConfig::default().max_message_size(Some(256 << 20));
    let (mut ws, _) = tungstenite::client::client_with_config(request, stream, Some(config))
        .map_err(|e| err(format!("handshake: {e}")))?;
    let frame = read_binary(&mut ws)?;
    let v = crate::wire::decode(&frame).map_err(RemoteError::Protocol)?;
    let meta = Metadata::from_value(&v).map_err(RemoteError::Protocol)?;
    let local = Executor::new(
        Execution::Queue {
            n_action_steps: meta.n_action_steps,
        },
        meta.chunk_size,
    );
    Ok(RemotePolicy {
        ws,
        meta,
        local,
        url: url.to_string(),
    })
}

fn read_binary(ws: &mut WebSocket<TcpStream>) -> Result<Vec<u8>, RemoteError> {
    loop {
        match ws.read() {
            Ok(Message::Binary(b)) => return Ok(b.to_vec()),
            Ok(Message::Text(t)) => return Err(RemoteError::Server(t.to_string())),
            Ok(Message::Close(f)) => {
                return Err(match f {
                    Some(f) => RemoteError::Closed {
                        code: f.code.into(),
                        reason: f.reason.to_string(),
                    },
                    None => RemoteError::Closed {
                        code: 1005,
                        reason: String::new(),
                    },
                });
            }
            Ok(_) => continue,
            Err(e) => return Err(RemoteError::Protocol(e.to_string())),
        }
    }
}

impl RemotePolicy {
    pub fn metadata(&self) -> &Metadata {
        &self.meta
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// How long a reply may take before the call fails.
    pub fn set_timeout(&mut self, t: Option<Duration>) {
        let _ = self.ws.get_ref().set_read_timeout(t);
    }

    /// Sends one encoded request and reads its reply.
    pub fn request(&mut self, frame: Vec<u8>) -> Result<(Reply, Timing), RemoteError> {
        self.ws
            .send(Message::Binary(frame.into()))
            .map_err(|e| RemoteError::Protocol(e.to_string()))?;
        let reply = read_binary(&mut self.ws)?;
        protocol::decode_reply(&reply).map_err(RemoteError::Protocol)
    }

    /// The whole chunk for `obs` (a chunk-mode server).
    pub fn infer(&mut self, obs: &Observation) -> Result<(Chunk, Timing), RemoteError> {
        if self.meta.mode != ServeMode::Chunk {
            return Err(RemoteError::Protocol(
                "the server runs in step mode: use select_action".into(),
            ));
        }
        match self.request(protocol::encode_observation(obs, false))? {
            (Reply::Chunk(c), t) => Ok((c, t)),
            (r, _) => Err(RemoteError::Protocol(format!(
                "expected `actions`, got {r:?}"
            ))),
        }
    }

    /// The execution this client runs against a chunk-mode server (a step-mode server runs its
    /// own, named in the metadata).
    pub fn set_execution(&mut self, e: Execution) -> Result<(), RemoteError> {
        if self.meta.mode == ServeMode::Step {
            return Err(RemoteError::Protocol(format!(
                "the server runs step mode with its own execution ({}); serve in chunk mode to choose it here",
                self.meta
                    .execution
                    .map_or("unknown".into(), |e| e.describe())
            )));
        }
        self.local = Executor::new(e, self.meta.chunk_size);
        Ok(())
    }

    pub fn execution(&self) -> Execution {
        match (self.meta.mode, self.meta.execution) {
            (ServeMode::Step, Some(e)) => e,
            _ => self.local.execution(),
        }
    }

    /// Starts a new episode: the server's executor in step mode, the local one in chunk mode.
    pub fn reset(&mut self) -> Result<(), RemoteError> {
        self.local.reset();
        if self.meta.mode == ServeMode::Step {
            let frame = crate::wire::encode(&crate::wire::map(vec![(
                protocol::RESET,
                rmpv::Value::Boolean(true),
            )]));
            self.request(frame)?;
        }
        Ok(())
    }

    /// This tick's action.
    pub fn select_action(&mut self, obs: &Observation) -> Result<Vec<f32>, RemoteError> {
        match self.meta.mode {
            ServeMode::Step => match self.request(protocol::encode_observation(obs, false))? {
                (Reply::Action(a, _), _) => Ok(a),
                (r, _) => Err(RemoteError::Protocol(format!(
                    "expected `action`, got {r:?}"
                ))),
            },
            ServeMode::Chunk => {
                let chunk = match self.local.needs_chunk() {
                    true => Some(self.infer(obs)?.0),
                    false => None,
                };
                self.local
                    .step(chunk)
                    .ok_or_else(|| RemoteError::Protocol("no action for this step".into()))
            }
        }
    }

    /// Closes the connection (1000).
    pub fn close(mut self) {
        let _ = self.ws.close(None);
        let _ = self.ws.flush();
    }
}

impl Controller for RemotePolicy {
    fn cameras(&self) -> &CameraShapes {
        &self.meta.cameras
    }

    fn env_state_dim(&self) -> Option<usize> {
        self.meta.env_state_dim
    }

    fn execution(&self) -> Execution {
        RemotePolicy::execution(self)
    }

    fn reset(&mut self) -> Result<(), InferError> {
        Ok(RemotePolicy::reset(self)?)
    }

    fn select_action(&mut self, obs: &Observation) -> Result<Vec<f32>, InferError> {
        Ok(RemotePolicy::select_action(self, obs)?)
    }
}
