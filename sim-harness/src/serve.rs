//! `sim-harness serve --stdio`: the closed loop as a learner's environment over a binary protocol on
//! stdin/stdout, so that training runs exactly the graph, shield, reward and metrics code of the RSU.
//!
//! Frames are a `u32` little-endian length followed by that many bytes of one postcard-encoded [`Request`]
//! (in) or [`Response`] (out). The format, field by field, is in `sim-harness/PROTOCOL.md`; the protocol is
//! versioned by [`VERSION`]. Nothing but frames is written to the output; logs go to stderr.

use std::io::{self, Read, Write};
use std::path::PathBuf;

use rsu_runtime::graph::{EDGE_FEATURES, N_MAX, NODE_FEATURES, RELATIONS};
use serde::{Deserialize, Serialize};

use crate::closed_loop::{Coupling, DT_S, Env, LoopConfig, Observation, Prepared, Transition};
use crate::scenario::ScenarioSpec;

/// Protocol version.
pub const VERSION: u32 = 1;
/// Longest frame accepted, bytes.
pub const MAX_FRAME_LEN: u32 = 1 << 20;
/// Longest episode accepted, s.
pub const MAX_DURATION_S: f64 = 1.0e6;

/// Scenario of a [`Request::Reset`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ScenarioName {
    /// The paper's continuous demand.
    Paper,
    /// The reference code's 4-vehicle episode.
    Reference,
}

/// What a client sends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Request {
    /// Protocol handshake; answered by [`Response::Ready`] when `version` is [`VERSION`].
    Hello {
        /// The client's protocol version.
        version: u32,
    },
    /// Ends any running episode and starts a new one; answered by [`Response::Observation`].
    Reset {
        /// Scenario.
        scenario: ScenarioName,
        /// Experiment seed (demand and SUMO's seed derive from it).
        seed: u64,
        /// Trade-off weight ω ∈ [0, 1].
        omega: f32,
        /// Simulated seconds; 0 keeps the scenario's own duration.
        duration_s: f64,
        /// Run the safety shield.
        shield: bool,
    },
    /// Applies accelerations `(vehicle number, m/s²)` to the last observation; answered by
    /// [`Response::Transition`].
    Step {
        /// Accelerations; vehicles without one plan locally.
        actions: Vec<(u32, f32)>,
    },
    /// Ends the session: SUMO is closed and the server exits 0 without answering.
    Close,
}

/// What the server answers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Response {
    /// Answer to `Hello`: the tensor contract's sizes.
    Ready {
        /// Protocol version of the server.
        version: u32,
        /// Node slots (most vehicles in one observation).
        n_max: u32,
        /// Relation types (`relation < relations`).
        relations: u32,
        /// Features per node.
        node_features: u32,
        /// Features per edge.
        edge_features: u32,
        /// Smallest acceleration the shield lets out, m/s².
        a_min: f32,
        /// Largest, m/s².
        a_max: f32,
        /// Step length, s.
        dt_s: f64,
    },
    /// Answer to `Reset`: the first observation.
    Observation(Observation),
    /// Answer to `Step`.
    Transition(Transition),
    /// A request that could not be served; the server keeps serving.
    Error {
        /// Why.
        message: String,
    },
}

/// How the server runs.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Folder for each episode's scenario files and SUMO output (reused from episode to episode).
    pub work_dir: PathBuf,
    /// Acceleration bounds of the actions, m/s².
    pub a_min: f32,
    /// See `a_min`.
    pub a_max: f32,
    /// How each episode's SUMO runs (libsumo: in this process, one episode's simulation at a time).
    pub coupling: Coupling,
    /// Run each episode in sumo-gui (TraCI only; libsumo has no GUI and the Reset is refused).
    pub gui: bool,
}

enum Incoming {
    Frame(Vec<u8>),
    Eof,
}

/// Reads into `buf` until full or end of input; returns the bytes read.
fn fill(input: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match input.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Why the session ends abnormally.
fn read_frame(input: &mut impl Read) -> Result<Incoming, String> {
    let mut len = [0u8; 4];
    match fill(input, &mut len).map_err(|e| format!("reading stdin: {e}"))? {
        0 => return Ok(Incoming::Eof),
        4 => {}
        n => return Err(format!("end of input inside a frame header ({n} of 4 bytes)")),
    }
    let len = u32::from_le_bytes(len);
    if len > MAX_FRAME_LEN {
        return Err(format!("frame length {len} exceeds {MAX_FRAME_LEN}: the stream cannot be resynchronised"));
    }
    let mut frame = vec![0u8; len as usize];
    let n = fill(input, &mut frame).map_err(|e| format!("reading stdin: {e}"))?;
    if n < frame.len() {
        return Err(format!("end of input inside a frame ({n} of {len} bytes)"));
    }
    Ok(Incoming::Frame(frame))
}

/// Decodes one request; the whole frame must be one value.
pub fn decode_request(frame: &[u8]) -> Result<Request, String> {
    match postcard::take_from_bytes::<Request>(frame) {
        Ok((request, [])) => Ok(request),
        Ok((_, rest)) => Err(format!("malformed request: {} trailing bytes", rest.len())),
        Err(e) => Err(format!("malformed request: {e}")),
    }
}

/// Writes one response frame.
pub fn write_response(output: &mut impl Write, response: &Response) -> io::Result<()> {
    let bytes = postcard::to_stdvec(response).map_err(io::Error::other)?;
    output.write_all(&(bytes.len() as u32).to_le_bytes())?;
    output.write_all(&bytes)?;
    output.flush()
}

fn error(message: impl Into<String>) -> Response {
    Response::Error { message: message.into() }
}

/// The session after an episode.
enum After {
    /// Another `Reset` arrived.
    Reset(Request),
    /// `Close` or end of input.
    Exit,
}

struct Server<'io, R, W> {
    input: &'io mut R,
    output: &'io mut W,
    options: &'io ServeOptions,
}

impl<R: Read, W: Write> Server<'_, R, W> {
    fn send(&mut self, response: &Response) -> Result<(), String> {
        write_response(self.output, response).map_err(|e| format!("writing stdout: {e}"))
    }

    /// The next well-formed request (malformed ones are answered with `Error`), or `None` at end of input.
    fn next(&mut self) -> Result<Option<Request>, String> {
        loop {
            match read_frame(self.input) {
                Ok(Incoming::Eof) => return Ok(None),
                Ok(Incoming::Frame(frame)) => match decode_request(&frame) {
                    Ok(request) => return Ok(Some(request)),
                    Err(message) => self.send(&error(message))?,
                },
                Err(message) => {
                    let _ = self.send(&error(message.clone()));
                    return Err(message);
                }
            }
        }
    }

    fn ready(&self, version: u32) -> Response {
        if version != VERSION {
            return error(format!("protocol version {version} is not supported; this server speaks {VERSION}"));
        }
        Response::Ready {
            version: VERSION,
            n_max: N_MAX as u32,
            relations: RELATIONS as u32,
            node_features: NODE_FEATURES as u32,
            edge_features: EDGE_FEATURES as u32,
            a_min: self.options.a_min,
            a_max: self.options.a_max,
            dt_s: DT_S,
        }
    }

    fn config(&self, reset: &Request) -> Result<LoopConfig, String> {
        let Request::Reset { scenario, seed, omega, duration_s, shield } = *reset else {
            return Err("not a Reset".into());
        };
        if !(0.0..=1.0).contains(&omega) {
            return Err(format!("omega {omega} is outside [0, 1]"));
        }
        if !(duration_s.is_finite() && (0.0..=MAX_DURATION_S).contains(&duration_s)) {
            return Err(format!("duration_s {duration_s} is outside [0, {MAX_DURATION_S}]"));
        }
        let spec = match scenario {
            ScenarioName::Paper => ScenarioSpec::paper(),
            ScenarioName::Reference => ScenarioSpec::reference(),
        };
        let spec = if duration_s > 0.0 { spec.with_duration_s(duration_s) } else { spec };
        Ok(LoopConfig {
            spec,
            seed,
            omega,
            shield,
            work_dir: self.options.work_dir.clone(),
            gui: self.options.gui,
            coupling: self.options.coupling,
            // The RSU's two guards together: with the shield off the learner drives alone (the paper's
            // training, which learns from its own collisions); with it on it learns behind what the RSU ships.
            liveness: shield,
        })
    }

    /// Runs the session: requests until `Close` or end of input.
    fn serve(&mut self) -> Result<(), String> {
        let mut pending = self.next()?;
        while let Some(request) = pending.take() {
            match request {
                Request::Hello { version } => {
                    let ready = self.ready(version);
                    self.send(&ready)?;
                }
                reset @ Request::Reset { .. } => match self.episode(&reset)? {
                    After::Reset(next) => {
                        pending = Some(next);
                        continue;
                    }
                    After::Exit => return Ok(()),
                },
                Request::Step { .. } => self.send(&error("no episode is running: send Reset"))?,
                Request::Close => return Ok(()),
            }
            pending = self.next()?;
        }
        Ok(())
    }

    /// One episode: from its `Reset` to the next `Reset`, `Close` or end of input.
    fn episode(&mut self, reset: &Request) -> Result<After, String> {
        let started = self.config(reset).and_then(|config| Prepared::new(&config).map(|p| (config, p)));
        let (config, prepared) = match started {
            Ok(ok) => ok,
            Err(message) => {
                self.send(&error(message))?;
                return self.idle();
            }
        };
        eprintln!(
            "sim-harness serve: episode {:?}, seed {}, omega {}, {} steps, shield {}",
            config.spec.scenario,
            config.seed,
            config.omega,
            prepared.steps(),
            config.shield
        );
        let (mut env, observation) = match Env::reset(&prepared, &config, self.options.a_min, self.options.a_max) {
            Ok(ok) => ok,
            Err(message) => {
                self.send(&error(message))?;
                return self.idle();
            }
        };
        self.send(&Response::Observation(observation))?;
        loop {
            match self.next_step()? {
                Err(after) => return Ok(after),
                Ok(actions) => {
                    let response = match env.step(&actions) {
                        Ok(transition) => Response::Transition(transition),
                        Err(message) => error(message),
                    };
                    self.send(&response)?;
                }
            }
        }
    }

    /// The next `Step`'s actions, answering any `Hello` on the way (the episode and idle loops both need
    /// this); `Err` when the loop ends instead: `Close`, end of input, or a `Reset`.
    fn next_step(&mut self) -> Result<Result<Vec<(u32, f32)>, After>, String> {
        loop {
            match self.next()? {
                None | Some(Request::Close) => return Ok(Err(After::Exit)),
                Some(reset @ Request::Reset { .. }) => return Ok(Err(After::Reset(reset))),
                Some(Request::Hello { version }) => {
                    let ready = self.ready(version);
                    self.send(&ready)?;
                }
                Some(Request::Step { actions }) => return Ok(Ok(actions)),
            }
        }
    }

    /// Without an episode, until the next `Reset`, `Close` or end of input.
    fn idle(&mut self) -> Result<After, String> {
        loop {
            match self.next_step()? {
                Err(after) => return Ok(after),
                Ok(_) => self.send(&error("no episode is running: send Reset"))?,
            }
        }
    }
}

/// Serves requests from `input`, answering on `output`, until `Close` or end of input (`Ok`). Fails only when
/// the stream itself breaks (an impossible frame length, input ending inside a frame, output closed).
pub fn serve(input: &mut impl Read, output: &mut impl Write, options: &ServeOptions) -> Result<(), String> {
    Server { input, output, options }.serve()
}
