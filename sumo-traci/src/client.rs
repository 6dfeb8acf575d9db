//! The connection to one SUMO process: commands, subscriptions and batched steps.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::process::ExitStatus;
use std::time::{Duration, Instant};

use crate::codec::{self, Reader, Value, put_command, put_f64, put_string, put_u8};
use crate::error::{CommandFailure, Result, TraciError};
use crate::ids::{INVALID_DOUBLE, cmd, domain, simulation, vehicle};
use crate::launch::{LaunchConfig, SumoBinary, SumoProcess, locate_sumo};
use crate::response::{StepResult, SubscriptionResult, VarValue, VehicleVars, read_subscription_result};

/// The TraCI API version this client speaks (SUMO 1.28).
pub const API_VERSION: i32 = 22;

/// Counters of the socket traffic, for checking that a step is one round trip.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IoStats {
    /// Messages sent.
    pub messages_sent: u64,
    /// `write` calls on the socket (one per message unless the kernel accepted a message only in part).
    pub write_calls: u64,
    /// Bytes sent.
    pub bytes_sent: u64,
    /// Messages received.
    pub messages_received: u64,
    /// Bytes received.
    pub bytes_received: u64,
}

/// Commands to send together with the next simulation step: per-vehicle set commands, encoded as they are
/// queued. [`Sumo::step`] sends them and the step in one message and empties the batch, which keeps its
/// buffers for the next step.
#[derive(Debug, Default)]
pub struct StepBatch {
    buf: Vec<u8>,
    /// Offset of each queued command in `buf`.
    starts: Vec<usize>,
    error: Option<TraciError>,
}

impl StepBatch {
    /// An empty batch.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of queued commands.
    pub fn len(&self) -> usize {
        self.starts.len()
    }

    /// Whether nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.starts.is_empty()
    }

    /// Drops the queued commands.
    pub fn clear(&mut self) {
        self.buf.clear();
        self.starts.clear();
        self.error = None;
    }

    /// Queues a set command `command` (e.g. 0xc4) of variable `var` on `object`.
    pub fn set(&mut self, command: u8, var: u8, object: &str, value: &Value) -> &mut Self {
        let start = self.buf.len();
        let r = put_command(&mut self.buf, command, |o| {
            put_u8(o, var);
            put_string(o, object)?;
            value.encode(o)
        });
        match r {
            Ok(()) => self.starts.push(start),
            Err(e) => {
                self.error.get_or_insert(e);
            }
        }
        self
    }

    /// Queues a vehicle set command.
    pub fn set_vehicle(&mut self, var: u8, vehicle_id: &str, value: &Value) -> &mut Self {
        self.set(cmd::SET_VEHICLE, var, vehicle_id, value)
    }

    /// setSpeed (0x40): the speed to hold from the next step on, m/s; it persists until released.
    pub fn set_speed(&mut self, vehicle_id: &str, speed: f64) -> &mut Self {
        self.set_vehicle(vehicle::SPEED, vehicle_id, &Value::Double(speed))
    }

    /// setSpeed −1: hands the speed back to SUMO's car-following model.
    pub fn release_speed(&mut self, vehicle_id: &str) -> &mut Self {
        self.set_speed(vehicle_id, -1.0)
    }

    /// setSpeedMode (0xb3); 32 turns every check off so that setSpeed is obeyed exactly.
    pub fn set_speed_mode(&mut self, vehicle_id: &str, mode: i32) -> &mut Self {
        self.set_vehicle(vehicle::SPEED_MODE, vehicle_id, &Value::Int(mode))
    }

    /// setLaneChangeMode (0xb6); 0 = no lane changes.
    pub fn set_lane_change_mode(&mut self, vehicle_id: &str, mode: i32) -> &mut Self {
        self.set_vehicle(vehicle::LANE_CHANGE_MODE, vehicle_id, &Value::Int(mode))
    }

    /// setAcceleration (0x72): `accel` m/s² for `duration` s.
    pub fn set_acceleration(&mut self, vehicle_id: &str, accel: f64, duration: f64) -> &mut Self {
        let value = Value::Compound(vec![Value::Double(accel), Value::Double(duration)]);
        self.set_vehicle(vehicle::ACCELERATION, vehicle_id, &value)
    }

    /// slowDown (0x14): reach `speed` m/s within `duration` s.
    pub fn slow_down(&mut self, vehicle_id: &str, speed: f64, duration: f64) -> &mut Self {
        let value = Value::Compound(vec![Value::Double(speed), Value::Double(duration)]);
        self.set_vehicle(vehicle::SLOW_DOWN, vehicle_id, &value)
    }

    /// Command id, variable and object of the queued command `index` (decoded from its bytes).
    fn describe(&self, index: usize) -> (u8, Option<u8>, Option<String>) {
        let start = self.starts[index];
        let end = self.starts.get(index + 1).copied().unwrap_or(self.buf.len());
        let mut r = Reader::new(&self.buf[start..end]);
        match r.command_header("queued command") {
            Ok((id, _)) => {
                let var = r.u8("queued command").ok();
                let object = r.string("queued command").ok();
                (id, var, object)
            }
            Err(_) => (0, None, None),
        }
    }
}

/// A connection to SUMO, normally to a child process started by [`Sumo::launch`]. Dropping it closes the
/// connection (command 0x7F) and ends the child.
#[derive(Debug)]
pub struct Sumo {
    stream: TcpStream,
    process: Option<SumoProcess>,
    io_timeout: Duration,
    port: u16,
    out: Vec<u8>,
    input: Vec<u8>,
    stats: IoStats,
    broken: Option<String>,
    closed: bool,
    junction: Option<String>,
    api_version: i32,
    software: String,
    empty_batch: StepBatch,
    /// While set (the handshake of a launched child), waiting for an answer also watches the child process.
    watch_child: bool,
}

/// Asks the OS for a free TCP port on the loopback interface (bind port 0, read it, close).
pub fn free_port() -> Result<u16> {
    let listener =
        TcpListener::bind(("127.0.0.1", 0)).map_err(|e| TraciError::Launch(format!("cannot find a free port: {e}")))?;
    listener.local_addr().map(|a| a.port()).map_err(|e| TraciError::Launch(format!("cannot find a free port: {e}")))
}

impl Sumo {
    /// Starts SUMO as configured, connects, and checks that it speaks API version [`API_VERSION`].
    pub fn launch(config: &LaunchConfig) -> Result<Sumo> {
        let binary = match &config.binary {
            Some(program) => SumoBinary { program: program.clone(), home: super::launch::home_of(program) },
            None => locate_sumo(config.gui)?,
        };
        // A port picked this way can be taken by someone else before SUMO binds it: retry with another. Then
        // the connection may even reach the other program's socket: the handshake watches the child, so a SUMO
        // that died on the taken port is noticed at once rather than after the I/O timeout.
        let mut attempt = 0;
        loop {
            attempt += 1;
            let port = match config.port {
                Some(port) => port,
                None => free_port()?,
            };
            let args = config.command_line(port)?;
            let mut process = SumoProcess::spawn(&binary, &args, config)?;
            let error = match Self::connect_to_child(&mut process, port, config) {
                Ok(stream) => {
                    let mut sumo = Sumo::from_stream(stream, port, config.io_timeout, Some(process))?;
                    sumo.watch_child = true;
                    let shaken = sumo.handshake();
                    sumo.watch_child = false;
                    match shaken {
                        Ok(()) => return Ok(sumo),
                        Err(e) => match sumo.process.take() {
                            Some(p) => {
                                process = p;
                                e
                            }
                            None => return Err(e),
                        },
                    }
                }
                Err(e) => e,
            };
            let port_taken = process.wait_for(Duration::from_millis(200)).is_some()
                && process.output_tail(20).contains("Address already in use");
            if !port_taken {
                return Err(error);
            }
            if config.port.is_some() {
                return Err(TraciError::Launch(format!(
                    "TraCI port {port} is already in use by another program (leave the port unset to pick a free \
                     one): {}",
                    process.describe()
                )));
            }
            if attempt >= 3 {
                return Err(error);
            }
        }
    }

    /// Connects to a SUMO already started elsewhere with `--remote-port` (no process is managed).
    pub fn connect(addr: SocketAddr, connect_timeout: Duration, io_timeout: Duration) -> Result<Sumo> {
        let deadline = Instant::now() + connect_timeout;
        let stream = loop {
            match TcpStream::connect_timeout(&addr, Duration::from_millis(250)) {
                Ok(s) => break s,
                Err(e) if Instant::now() >= deadline => {
                    return Err(TraciError::Launch(format!(
                        "cannot connect to {addr} within {connect_timeout:?}: {e}"
                    )));
                }
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        };
        let mut sumo = Sumo::from_stream(stream, addr.port(), io_timeout, None)?;
        sumo.handshake()?;
        Ok(sumo)
    }

    fn connect_to_child(process: &mut SumoProcess, port: u16, config: &LaunchConfig) -> Result<TcpStream> {
        let addr = SocketAddr::from(([127, 0, 0, 1], port));
        let started = Instant::now();
        let mut delay = Duration::from_millis(5);
        loop {
            if process.try_status().is_some() {
                return Err(TraciError::Launch(format!(
                    "SUMO ended before accepting the connection on port {port}: {}",
                    process.describe()
                )));
            }
            match TcpStream::connect_timeout(&addr, Duration::from_millis(250)) {
                Ok(stream) => return Ok(stream),
                Err(e) if started.elapsed() >= config.connect_timeout => {
                    let _ = process.kill();
                    return Err(TraciError::Launch(format!(
                        "no connection to SUMO on port {port} within {:?} ({e}); killed it: {}",
                        config.connect_timeout,
                        process.describe()
                    )));
                }
                Err(_) => {
                    std::thread::sleep(delay);
                    delay = (delay * 2).min(Duration::from_millis(100));
                }
            }
        }
    }

    fn from_stream(stream: TcpStream, port: u16, io_timeout: Duration, process: Option<SumoProcess>) -> Result<Sumo> {
        let setup = |e: std::io::Error| TraciError::Launch(format!("cannot configure the TraCI socket: {e}"));
        stream.set_nodelay(true).map_err(setup)?;
        stream.set_read_timeout(Some(io_timeout)).map_err(setup)?;
        stream.set_write_timeout(Some(io_timeout)).map_err(setup)?;
        Ok(Sumo {
            stream,
            process,
            io_timeout,
            port,
            out: Vec::with_capacity(4096),
            input: Vec::with_capacity(4096),
            stats: IoStats::default(),
            broken: None,
            closed: false,
            junction: None,
            api_version: 0,
            software: String::new(),
            empty_batch: StepBatch::new(),
            watch_child: false,
        })
    }

    fn handshake(&mut self) -> Result<()> {
        let (api, software) = self.get_version()?;
        self.api_version = api;
        self.software = software.clone();
        if api != API_VERSION {
            return Err(TraciError::Version { api, software });
        }
        // The step's end time comes back with every step through this subscription; a getTime in the step
        // message would not do: SUMO executes the commands after a simulationStep before the step.
        self.subscribe_simulation(&[])?;
        Ok(())
    }

    /// The API version and software string SUMO reported at connection time, e.g. (22, "SUMO 1.28.0").
    pub fn version(&self) -> (i32, &str) {
        (self.api_version, &self.software)
    }

    /// The port SUMO listens on.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The SUMO process id, when this client started it.
    pub fn pid(&self) -> Option<u32> {
        self.process.as_ref().map(SumoProcess::id)
    }

    /// The last `max_lines` lines SUMO printed (warnings, errors), when this client started it.
    pub fn output_tail(&mut self, max_lines: usize) -> String {
        self.process.as_mut().map(|p| p.output_tail(max_lines)).unwrap_or_default()
    }

    /// Socket traffic so far.
    pub fn io_stats(&self) -> IoStats {
        self.stats
    }

    /// Changes the socket read/write timeout.
    pub fn set_io_timeout(&mut self, timeout: Duration) -> Result<()> {
        let setup = |e: std::io::Error| TraciError::Io { context: "setting the socket timeout".into(), source: e };
        self.stream.set_read_timeout(Some(timeout)).map_err(setup)?;
        self.stream.set_write_timeout(Some(timeout)).map_err(setup)?;
        self.io_timeout = timeout;
        Ok(())
    }

    /// Kills the SUMO process without closing the connection (what a crash looks like). Later commands
    /// fail.
    pub fn kill_process(&mut self) -> Result<()> {
        match self.process.as_mut() {
            Some(p) => p.kill().map_err(|e| TraciError::Io { context: "killing SUMO".into(), source: e }),
            None => Ok(()),
        }
    }

    // ---------------------------------------------------------------------------------------------------
    // Transport.

    /// What is known about SUMO, appended to I/O error contexts.
    fn process_note(&mut self) -> String {
        match self.process.as_mut() {
            Some(p) => {
                // A process that just died may not be reaped yet when its socket resets.
                p.wait_for(Duration::from_millis(200));
                format!("; {}", p.describe())
            }
            None => String::new(),
        }
    }

    fn io_failure(&mut self, e: std::io::Error, what: &str) -> TraciError {
        let context = format!("{what}{}", self.process_note());
        self.broken = Some(format!("{what}: {e}"));
        match e.kind() {
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => {
                TraciError::Timeout { context, after: self.io_timeout }
            }
            _ => TraciError::Io { context, source: e },
        }
    }

    /// Sends `self.out` (a finished message) and reads one response message into `self.input` (without its
    /// length field).
    fn round_trip(&mut self, what: &str) -> Result<()> {
        if let Some(why) = &self.broken {
            return Err(TraciError::Broken(why.clone()));
        }
        if self.closed {
            return Err(TraciError::Broken("the connection was closed".into()));
        }
        codec::finish_message(&mut self.out)?;
        let mut sent = 0;
        while sent < self.out.len() {
            self.stats.write_calls += 1;
            match self.stream.write(&self.out[sent..]) {
                Ok(0) => {
                    let e = std::io::Error::new(std::io::ErrorKind::WriteZero, "socket accepted no bytes");
                    return Err(self.io_failure(e, &format!("sending {what}")));
                }
                Ok(n) => sent += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io_failure(e, &format!("sending {what}"))),
            }
        }
        self.stats.messages_sent += 1;
        self.stats.bytes_sent += sent as u64;

        if self.watch_child {
            self.wait_for_answer(what)?;
        }
        let mut header = [0u8; 4];
        if let Err(e) = self.stream.read_exact(&mut header) {
            return Err(self.io_failure(e, &format!("waiting for the answer to {what}")));
        }
        let len = match codec::message_len(header) {
            Ok(len) => len,
            Err(e) => {
                self.broken = Some(e.to_string());
                return Err(e);
            }
        };
        self.input.resize(len - 4, 0);
        let mut input = std::mem::take(&mut self.input);
        let read = self.stream.read_exact(&mut input);
        self.input = input;
        if let Err(e) = read {
            return Err(self.io_failure(e, &format!("reading the answer to {what}")));
        }
        self.stats.messages_received += 1;
        self.stats.bytes_received += len as u64;
        Ok(())
    }

    /// Waits until an answer can be read, in short slices, checking between them that the child process still
    /// runs: a child that ended means the connection reached some other program (SUMO could not bind the port).
    fn wait_for_answer(&mut self, what: &str) -> Result<()> {
        let slice = Duration::from_millis(50).min(self.io_timeout).max(Duration::from_millis(1));
        let started = Instant::now();
        let _ = self.stream.set_read_timeout(Some(slice));
        let outcome = loop {
            let mut byte = [0u8; 1];
            match self.stream.peek(&mut byte) {
                Ok(_) => break Ok(()),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut | std::io::ErrorKind::Interrupted
                    ) =>
                {
                    if let Some(p) = self.process.as_mut()
                        && p.try_status().is_some()
                    {
                        let why = format!("SUMO ended before answering {what} on port {}: {}", self.port, p.describe());
                        self.broken = Some(why.clone());
                        break Err(TraciError::Launch(why));
                    }
                    if started.elapsed() >= self.io_timeout {
                        break Err(self.io_failure(e, &format!("waiting for the answer to {what}")));
                    }
                }
                // Reading will report it.
                Err(_) => break Ok(()),
            }
        };
        let _ = self.stream.set_read_timeout(Some(self.io_timeout));
        outcome
    }

    /// The exit status of the SUMO process this client started, once it has ended (a crash, a kill).
    pub fn exit_status(&mut self) -> Option<ExitStatus> {
        self.process.as_mut().and_then(SumoProcess::try_status)
    }

    /// Runs `parse` on the last response.
    fn parse<T>(&mut self, parse: impl FnOnce(&mut Reader<'_>) -> Result<T>) -> Result<T> {
        let input = std::mem::take(&mut self.input);
        let mut r = Reader::new(&input);
        let result = parse(&mut r);
        self.input = input;
        result
    }

    /// Sends one command and returns its response message for `parse`.
    fn single(&mut self, what: &str, id: u8, body: impl FnOnce(&mut Vec<u8>) -> Result<()>) -> Result<()> {
        codec::start_message(&mut self.out);
        put_command(&mut self.out, id, body)?;
        self.round_trip(what)
    }

    fn check_status(r: &mut Reader<'_>, id: u8, var: Option<u8>, object: Option<&str>) -> Result<()> {
        match r.status(id)? {
            None => Ok(()),
            Some((kind, description)) => Err(TraciError::Command(CommandFailure {
                command: id,
                variable: var,
                object: object.map(str::to_string),
                kind,
                description,
            })),
        }
    }

    // ---------------------------------------------------------------------------------------------------
    // Plain commands.

    /// getVersion (0x00): (API version, software string).
    pub fn get_version(&mut self) -> Result<(i32, String)> {
        self.single("getVersion", cmd::GET_VERSION, |_| Ok(()))?;
        self.parse(|r| {
            Self::check_status(r, cmd::GET_VERSION, None, None)?;
            let (id, _) = r.command_header("getVersion response")?;
            if id != cmd::GET_VERSION {
                return Err(TraciError::protocol(format!("getVersion answered by command 0x{id:02x}")));
            }
            let api = r.i32("getVersion API version")?;
            let software = r.string("getVersion software")?;
            r.expect_end("getVersion response")?;
            Ok((api, software))
        })
    }

    /// A get command: `command` (0xa4 vehicle, 0xab simulation, …), variable `var` of `object`.
    pub fn get(&mut self, command: u8, var: u8, object: &str) -> Result<Value> {
        let what = format!("get 0x{command:02x} variable 0x{var:02x} of '{object}'");
        self.single(&what, command, |o| {
            put_u8(o, var);
            put_string(o, object)
        })?;
        self.parse(|r| {
            Self::check_status(r, command, Some(var), Some(object))?;
            let value = read_get_response(r, command, var, object)?;
            r.expect_end(&what)?;
            Ok(value)
        })
    }

    /// A set command, sent on its own (use [`StepBatch`] inside the control loop).
    pub fn set(&mut self, command: u8, var: u8, object: &str, value: &Value) -> Result<()> {
        let what = format!("set 0x{command:02x} variable 0x{var:02x} of '{object}'");
        self.single(&what, command, |o| {
            put_u8(o, var);
            put_string(o, object)?;
            value.encode(o)
        })?;
        self.parse(|r| {
            Self::check_status(r, command, Some(var), Some(object))?;
            r.expect_end(&what)
        })
    }

    fn get_f64(&mut self, command: u8, var: u8, object: &str) -> Result<f64> {
        match self.get(command, var, object)? {
            Value::Double(d) => Ok(d),
            other => Err(unexpected_type(command, var, "double", &other)),
        }
    }

    fn get_i32(&mut self, command: u8, var: u8, object: &str) -> Result<i32> {
        match self.get(command, var, object)? {
            Value::Int(i) => Ok(i),
            other => Err(unexpected_type(command, var, "int", &other)),
        }
    }

    fn get_string_list(&mut self, command: u8, var: u8, object: &str) -> Result<Vec<String>> {
        match self.get(command, var, object)? {
            Value::StringList(l) => Ok(l),
            other => Err(unexpected_type(command, var, "stringList", &other)),
        }
    }

    /// Simulation time, s: the end of the last step.
    pub fn time(&mut self) -> Result<f64> {
        self.get_f64(cmd::GET_SIMULATION, simulation::TIME, "")
    }

    /// Step length, s.
    pub fn step_length(&mut self) -> Result<f64> {
        self.get_f64(cmd::GET_SIMULATION, simulation::DELTA_T, "")
    }

    /// Vehicles in the network plus those waiting to be inserted; 0 once the demand is exhausted.
    pub fn min_expected_number(&mut self) -> Result<i32> {
        self.get_i32(cmd::GET_SIMULATION, simulation::MIN_EXPECTED_NUMBER, "")
    }

    /// Ids of the vehicles in the network.
    pub fn vehicle_ids(&mut self) -> Result<Vec<String>> {
        self.get_string_list(cmd::GET_VEHICLE, vehicle::ID_LIST, "")
    }

    /// The edges of a vehicle's route.
    pub fn vehicle_route(&mut self, vehicle_id: &str) -> Result<Vec<String>> {
        self.get_string_list(cmd::GET_VEHICLE, vehicle::EDGES, vehicle_id)
    }

    // ---------------------------------------------------------------------------------------------------
    // Subscriptions.

    fn subscribe(
        &mut self,
        what: &str,
        id: u8,
        object: &str,
        body: impl FnOnce(&mut Vec<u8>) -> Result<()>,
    ) -> Result<SubscriptionResult> {
        self.single(what, id, |o| {
            put_f64(o, INVALID_DOUBLE);
            put_f64(o, INVALID_DOUBLE);
            put_string(o, object)?;
            body(o)
        })?;
        self.parse(|r| {
            Self::check_status(r, id, None, Some(object))?;
            let result = read_subscription_result(r)?;
            r.expect_end(what)?;
            Ok(result)
        })
    }

    /// Junction context subscription (0x89, domain vehicles): every vehicle within `range` m of the
    /// junction, with the variables `vars` (e.g. [`crate::VEHICLE_VARS`]), from now on in every
    /// [`StepResult::vehicles`]. Returns the current vehicles. Subscribing again replaces the variable set;
    /// only the last junction subscribed fills `vehicles` (others land in [`StepResult::other`]).
    pub fn subscribe_junction_context(
        &mut self,
        junction_id: &str,
        range: f64,
        vars: &[u8],
    ) -> Result<BTreeMap<String, VehicleVars>> {
        let n = var_count(vars)?;
        let what = format!("junction context subscription on '{junction_id}'");
        let result = self.subscribe(&what, cmd::SUBSCRIBE_JUNCTION_CONTEXT, junction_id, |o| {
            put_u8(o, domain::VEHICLE);
            put_f64(o, range);
            put_u8(o, n);
            o.extend_from_slice(vars);
            Ok(())
        })?;
        self.junction = Some(junction_id.to_string());
        let mut step = StepResult::default();
        step.absorb(vec![result], Some(junction_id))?;
        Ok(step.vehicles)
    }

    /// Simulation variable subscription (0xdb): e.g. departed 0x74, arrived 0x7a, colliding 0x81 and
    /// collision details 0x23, reported in every [`StepResult`]. Returns the current values.
    ///
    /// SUMO merges the variables with those subscribed before (the order of the results may change); the
    /// time (0x66) is always included, as the client subscribes to it when it connects.
    pub fn subscribe_simulation(&mut self, vars: &[u8]) -> Result<Vec<(u8, VarValue)>> {
        let mut all = vars.to_vec();
        if !all.contains(&simulation::TIME) {
            all.push(simulation::TIME);
        }
        let n = var_count(&all)?;
        let result = self.subscribe("simulation subscription", cmd::SUBSCRIBE_SIMULATION, "", |o| {
            put_u8(o, n);
            o.extend_from_slice(&all);
            Ok(())
        })?;
        match result {
            SubscriptionResult::Variable { vars, .. } => Ok(vars),
            other => Err(TraciError::protocol(format!("simulation subscription answered with {other:?}"))),
        }
    }

    /// Vehicle variable subscription (0xd4) on one vehicle (parameter-free variables only); its results
    /// arrive in [`StepResult::other`] until the vehicle leaves. Returns the current values.
    pub fn subscribe_vehicle(&mut self, vehicle_id: &str, vars: &[u8]) -> Result<Vec<(u8, VarValue)>> {
        let n = var_count(vars)?;
        let what = format!("subscription to vehicle '{vehicle_id}'");
        let result = self.subscribe(&what, cmd::SUBSCRIBE_VEHICLE, vehicle_id, |o| {
            put_u8(o, n);
            o.extend_from_slice(vars);
            Ok(())
        })?;
        match result {
            SubscriptionResult::Variable { vars, .. } => Ok(vars),
            other => Err(TraciError::protocol(format!("vehicle subscription answered with {other:?}"))),
        }
    }

    // ---------------------------------------------------------------------------------------------------
    // Stepping.

    /// One simulation step with nothing queued.
    pub fn simulation_step(&mut self) -> Result<StepResult> {
        let mut batch = std::mem::take(&mut self.empty_batch);
        batch.clear();
        let result = self.step(&mut batch);
        self.empty_batch = batch;
        result
    }

    /// Sends the batch's commands and simulationStep (0x02, target 0 = one step) in **one** message, checks
    /// every status and returns the step's subscription results. The batch is emptied.
    ///
    /// A rejected set command does not stop SUMO from executing the rest of the message: the result is
    /// then [`TraciError::Rejected`] carrying the failures and the step's result.
    ///
    /// SUMO 1.28 runs the step only after every other command of the message, whatever their order (their
    /// answers come first), and closes the connection when a message holds two steps: the step goes last
    /// and alone.
    pub fn step(&mut self, batch: &mut StepBatch) -> Result<StepResult> {
        if let Some(e) = batch.error.take() {
            batch.clear();
            return Err(e);
        }
        codec::start_message(&mut self.out);
        self.out.extend_from_slice(&batch.buf);
        put_command(&mut self.out, cmd::SIMULATION_STEP, |o| {
            put_f64(o, 0.0);
            Ok(())
        })?;
        let sent = self.round_trip("a simulation step");
        if let Err(e) = sent {
            batch.clear();
            return Err(e);
        }
        let junction = self.junction.take();
        let parsed = self.parse(|r| parse_step_response(r, batch, junction.as_deref()));
        self.junction = junction;
        batch.clear();
        parsed
    }

    // ---------------------------------------------------------------------------------------------------
    // Shutdown.

    /// Sends close (0x7F), waits for SUMO to end (up to 5 s, then kills it) and returns its exit status
    /// (`None` for a SUMO this client did not start).
    pub fn close(mut self) -> Result<Option<ExitStatus>> {
        let sent = self.send_close();
        let status = self.finish_process(Duration::from_secs(5));
        sent.map(|()| status)
    }

    fn send_close(&mut self) -> Result<()> {
        self.single("close", cmd::CLOSE, |_| Ok(()))?;
        self.closed = true;
        self.parse(|r| {
            Self::check_status(r, cmd::CLOSE, None, None)?;
            r.expect_end("close response")
        })
    }

    fn finish_process(&mut self, grace: Duration) -> Option<ExitStatus> {
        let p = self.process.as_mut()?;
        match p.wait_for(grace) {
            Some(s) => Some(s),
            None => {
                let _ = p.kill();
                p.try_status()
            }
        }
    }
}

impl Drop for Sumo {
    fn drop(&mut self) {
        // A broken connection means a dead or hung SUMO: no point in waiting for it.
        let mut grace = Duration::ZERO;
        if !self.closed && self.broken.is_none() {
            let _ = self.set_io_timeout(Duration::from_secs(2));
            if self.send_close().is_ok() {
                grace = Duration::from_secs(3);
            }
        }
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
        self.finish_process(grace);
        // The process (if any) is killed and reaped by its own Drop.
    }
}

fn var_count(vars: &[u8]) -> Result<u8> {
    u8::try_from(vars.len()).map_err(|_| TraciError::protocol(format!("{} variables in one subscription", vars.len())))
}

fn unexpected_type(command: u8, var: u8, expected: &str, got: &Value) -> TraciError {
    TraciError::protocol(format!(
        "get 0x{command:02x} variable 0x{var:02x}: expected a {expected}, got a {}",
        got.type_name()
    ))
}

/// The result part of a get response (after its status): header with id `command + 0x10`, variable,
/// object id, typed value.
fn read_get_response(r: &mut Reader<'_>, command: u8, var: u8, object: &str) -> Result<Value> {
    let what = format!("response to get 0x{command:02x} variable 0x{var:02x}");
    let (id, _) = r.command_header(&what)?;
    if id != command.wrapping_add(cmd::RESPONSE_OFFSET) {
        return Err(TraciError::protocol(format!("{what}: answered by command 0x{id:02x}")));
    }
    let got_var = r.u8(&what)?;
    let got_object = r.string(&what)?;
    if got_var != var || got_object != object {
        return Err(TraciError::protocol(format!(
            "{what} on '{object}': the answer is for variable 0x{got_var:02x} of '{got_object}'"
        )));
    }
    r.value(&what)
}

/// Parses the answer to a step message: one status per queued command, then the simulationStep status with
/// its subscription results.
pub(crate) fn parse_step_response(r: &mut Reader<'_>, batch: &StepBatch, junction: Option<&str>) -> Result<StepResult> {
    let mut failures = Vec::new();
    for index in 0..batch.len() {
        let (command, variable, object) = batch.describe(index);
        if let Some((kind, description)) = r.status(command)? {
            failures.push(CommandFailure { command, variable, object, kind, description });
        }
    }
    let step_status = r.status(cmd::SIMULATION_STEP)?;
    let mut step = None;
    if step_status.is_none() {
        let n = r.i32("number of subscription results")?;
        let n = usize::try_from(n)
            .map_err(|_| TraciError::protocol(format!("negative number of subscription results {n}")))?;
        // Each result takes at least a 2-byte header, a 4-byte id length and a byte.
        if n.saturating_mul(7) > r.remaining() {
            return Err(TraciError::protocol(format!(
                "{n} subscription results announced, only {} bytes left",
                r.remaining()
            )));
        }
        let mut results = Vec::with_capacity(n);
        for _ in 0..n {
            results.push(read_subscription_result(r)?);
        }
        // NaN unless the simulation subscription brings the time (it does: see `handshake`).
        let mut s = StepResult { time: f64::NAN, ..StepResult::default() };
        s.absorb(results, junction)?;
        step = Some(s);
    }
    r.expect_end("the step response")?;
    if let Some((kind, description)) = step_status {
        failures.push(CommandFailure {
            command: cmd::SIMULATION_STEP,
            variable: None,
            object: None,
            kind,
            description,
        });
    }
    match (step, failures.is_empty()) {
        (Some(s), true) => Ok(s),
        (step, _) => Err(TraciError::Rejected { failures, step: step.map(Box::new) }),
    }
}

#[cfg(test)]
mod tests {
    use super::super::codec::{put_i32, put_string_list};
    use super::super::error::StatusKind;
    use super::super::ids::types;
    use super::*;

    fn status(out: &mut Vec<u8>, id: u8, result: u8, text: &str) {
        put_command(out, id, |o| {
            put_u8(o, result);
            put_string(o, text)
        })
        .unwrap();
    }

    fn response(set_results: &[u8], step_ok: bool, departed: &[&str]) -> Vec<u8> {
        let mut out = Vec::new();
        for &r in set_results {
            status(&mut out, cmd::SET_VEHICLE, r, if r == 0 { "" } else { "Vehicle 'x' is not known" });
        }
        if step_ok {
            status(&mut out, cmd::SIMULATION_STEP, 0, "");
            put_i32(&mut out, 1);
            put_command(&mut out, 0xeb, |o| {
                put_string(o, "")?;
                put_u8(o, 2);
                put_u8(o, simulation::TIME);
                put_u8(o, 0);
                Value::Double(0.5).encode(o)?;
                put_u8(o, simulation::DEPARTED_IDS);
                put_u8(o, 0);
                put_u8(o, types::STRING_LIST);
                put_string_list(o, departed)
            })
            .unwrap();
        } else {
            status(&mut out, cmd::SIMULATION_STEP, 0xFF, "simulation ended");
        }
        out
    }

    fn batch(n: usize) -> StepBatch {
        let mut b = StepBatch::new();
        for i in 0..n {
            b.set_speed(&format!("v{i}"), 3.0);
        }
        b
    }

    #[test]
    fn step_response_with_every_status_ok() {
        let bytes = response(&[0, 0], true, &["a", "b"]);
        let s = parse_step_response(&mut Reader::new(&bytes), &batch(2), None).unwrap();
        assert_eq!(s.departed, ["a", "b"]);
        assert_eq!(s.time, 0.5);
    }

    #[test]
    fn rejected_commands_name_the_vehicle_and_keep_the_step() {
        let bytes = response(&[0, 0xFF], true, &["a"]);
        match parse_step_response(&mut Reader::new(&bytes), &batch(2), None) {
            Err(TraciError::Rejected { failures, step: Some(step) }) => {
                assert_eq!(failures.len(), 1);
                assert_eq!(failures[0].object.as_deref(), Some("v1"));
                assert_eq!(failures[0].variable, Some(vehicle::SPEED));
                assert_eq!(failures[0].kind, StatusKind::Error);
                assert_eq!(step.departed, ["a"]);
            }
            other => panic!("{other:?}"),
        }
        let bytes = response(&[], false, &[]);
        match parse_step_response(&mut Reader::new(&bytes), &batch(0), None) {
            Err(TraciError::Rejected { failures, step: None }) => {
                assert_eq!(failures[0].command, cmd::SIMULATION_STEP);
                assert_eq!(failures[0].description, "simulation ended");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn malformed_step_responses_are_protocol_errors() {
        let bytes = response(&[0, 0], true, &["a", "b"]);
        let b = batch(2);
        for cut in 0..bytes.len() {
            let r = parse_step_response(&mut Reader::new(&bytes[..cut]), &b, None);
            assert!(matches!(r, Err(TraciError::Protocol(_))), "cut at {cut}: {r:?}");
        }
        // Fewer commands queued than statuses: trailing bytes.
        let r = parse_step_response(&mut Reader::new(&bytes), &batch(1), None);
        assert!(matches!(r, Err(TraciError::Protocol(_))), "{r:?}");
        let mut extra = bytes.clone();
        extra.push(0);
        let r = parse_step_response(&mut Reader::new(&extra), &b, None);
        assert!(matches!(&r, Err(TraciError::Protocol(m)) if m.contains("unexpected byte")), "{r:?}");
    }

    #[test]
    fn batch_encodes_commands_back_to_back() {
        let mut b = StepBatch::new();
        b.set_speed_mode("veh", 32).set_speed("veh", 5.0).set_lane_change_mode("veh", 0).release_speed("w");
        assert_eq!(b.len(), 4);
        assert_eq!(b.describe(1), (cmd::SET_VEHICLE, Some(vehicle::SPEED), Some("veh".to_string())));
        assert_eq!(b.describe(3).2.as_deref(), Some("w"));
        // setSpeedMode 32 on "veh": len, 0xc4, 0xb3, string "veh", int type, 32.
        assert_eq!(&b.buf[..b.starts[1]], &[15, 0xc4, 0xb3, 0, 0, 0, 3, b'v', b'e', b'h', 0x09, 0, 0, 0, 32]);
        b.clear();
        assert!(b.is_empty());
    }

    mod properties {
        use super::*;
        use proptest::prelude::*;

        proptest! {
            #[test]
            fn random_step_responses_never_panic(
                bytes in prop::collection::vec(any::<u8>(), 0..128),
                n in 0usize..3,
            ) {
                let _ = parse_step_response(&mut Reader::new(&bytes), &batch(n), Some("C"));
            }

            #[test]
            fn corrupted_step_responses_never_panic(i in 0usize..200, byte in any::<u8>()) {
                let mut bytes = response(&[0, 0xFF], true, &["a", "bb"]);
                let i = i % bytes.len();
                bytes[i] = byte;
                let _ = parse_step_response(&mut Reader::new(&bytes), &batch(2), Some("C"));
            }
        }
    }
}
