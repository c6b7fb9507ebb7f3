//! The Robotiq gripper URCap's socket (TCP port 63352 on the UR controller): a client
//! ([`Gripper`]) and a simulated server ([`RobotiqSim`]) that speaks the same protocol on loopback.
//!
//! ## Protocol
//! ASCII lines, one request per line, one reply per request:
//! - `SET VAR n` (several `VAR n` pairs may follow one `SET`) → `ack`. Writable variables: `ACT`
//!   (activate; 0 resets), `GTO` (go to the requested position while 1), `POS` (requested
//!   position, 0 open … 255 closed), `SPE` (speed 0…255), `FOR` (force 0…255), `ATR`, `ARD`
//!   (automatic release; accepted, not simulated).
//! - `GET VAR` → `VAR n`. Besides the writable ones: `STA` (0 reset, 1 activating, 3 active),
//!   `PRE` (echo of the requested position), `OBJ` ([`ObjectStatus`]), `FLT` (fault code, 0 ok).
//!   While the robot is emergency-stopped the URCap answers `VAR ?` ([`GripperError::Unavailable`]).
//!
//! The URCap terminates replies with a newline; some clients see a bare `ack`, so the client
//! also accepts a reply that is not followed by a newline within a short grace time.
//!
//! Activation: the gripper must report `STA 3` before a `GTO` motion is accepted (the real
//! gripper raises fault 0x05 otherwise), so [`Gripper::activate`] sends `SET ACT 1`, waits for
//! `STA 3`, then sends `SET GTO 1`. Positions are followed while `GTO` is 1.
//!
//! The simulator answers a line it cannot parse with `ERR <reason>` (the real URCap's answer
//! to garbage is not documented); the client reports any such reply as
//! [`GripperError::UnexpectedReply`].
use std::io::{self, ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Requested position of a closed gripper.
pub const CLOSED: u8 = 255;
/// Requested position of an open gripper.
pub const OPEN: u8 = 0;

/// The gripper command from a policy action's gripper component: the training data's sign
/// convention is + closed, − open (zero and NaN are open).
pub fn closed_from_action(a: f64) -> bool {
    a > 0.0
}

/// `GET OBJ`: the object detection status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ObjectStatus {
    /// Fingers moving toward the requested position.
    Moving = 0,
    /// Stopped by an object while opening.
    DetectedOpening = 1,
    /// Stopped by an object while closing (a grasp).
    DetectedClosing = 2,
    /// At the requested position, no object detected.
    AtPosition = 3,
}

impl ObjectStatus {
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Self::Moving),
            1 => Some(Self::DetectedOpening),
            2 => Some(Self::DetectedClosing),
            3 => Some(Self::AtPosition),
            _ => None,
        }
    }
}

/// `GET STA`: the activation status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum GripperStatus {
    Reset = 0,
    Activating = 1,
    Active = 3,
}

impl GripperStatus {
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Self::Reset),
            1 => Some(Self::Activating),
            3 => Some(Self::Active),
            _ => None,
        }
    }
}

/// Errors of the client and the simulator.
#[derive(Debug, thiserror::Error)]
pub enum GripperError {
    #[error("gripper at {addr}: cannot connect: {source}")]
    Connect {
        addr: SocketAddr,
        #[source]
        source: io::Error,
    },
    #[error("gripper at {addr}: no reply to `{command}` within {timeout:?}")]
    Timeout {
        addr: SocketAddr,
        command: String,
        timeout: Duration,
    },
    #[error("gripper at {addr}: the connection was closed (during `{command}`)")]
    Closed { addr: SocketAddr, command: String },
    #[error("gripper at {addr}: unexpected reply to `{command}`: `{reply}`")]
    UnexpectedReply {
        addr: SocketAddr,
        command: String,
        reply: String,
    },
    #[error(
        "gripper at {addr}: `{command}` answered `{reply}`: the gripper cannot report it now \
         (robot emergency-stopped?)"
    )]
    Unavailable {
        addr: SocketAddr,
        command: String,
        reply: String,
    },
    #[error("gripper at {addr}: I/O error during `{command}`: {source}")]
    Io {
        addr: SocketAddr,
        command: String,
        #[source]
        source: io::Error,
    },
    #[error("gripper at {addr}: not active {timeout:?} after `SET ACT 1` (last STA {last_sta})")]
    ActivationTimeout {
        addr: SocketAddr,
        timeout: Duration,
        last_sta: u8,
    },
    #[error("gripper at {addr}: still moving {timeout:?} after the command (POS {position})")]
    MotionTimeout {
        addr: SocketAddr,
        timeout: Duration,
        position: u8,
    },
    #[error("gripper simulator: cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: io::Error,
    },
}

/// Time a reply not followed by a newline is given before it counts as complete.
const UNTERMINATED_GRACE: Duration = Duration::from_millis(20);
/// Longest reply line the client accepts.
const MAX_REPLY: usize = 256;
/// Polling interval of [`Gripper::activate`] and [`Gripper::wait_until_stopped`].
const POLL: Duration = Duration::from_millis(10);

fn is_timeout(e: &io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut)
}

fn is_closed(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        ErrorKind::BrokenPipe
            | ErrorKind::ConnectionReset
            | ErrorKind::ConnectionAborted
            | ErrorKind::NotConnected
            | ErrorKind::UnexpectedEof
    )
}

/// A connection to the gripper URCap. Requests are synchronous: each waits for its reply for at
/// most the timeout given to [`Gripper::connect`] (see [`Gripper::set_timeout`]).
#[derive(Debug)]
pub struct Gripper {
    stream: TcpStream,
    addr: SocketAddr,
    timeout: Duration,
    buf: Vec<u8>,
}

impl Gripper {
    /// Connect within `timeout`, which also bounds every later reply.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, GripperError> {
        let timeout = timeout.max(Duration::from_millis(1));
        let stream = TcpStream::connect_timeout(&addr, timeout)
            .map_err(|source| GripperError::Connect { addr, source })?;
        // Small request/reply lines: do not let Nagle hold them back.
        stream
            .set_nodelay(true)
            .map_err(|source| GripperError::Connect { addr, source })?;
        stream
            .set_write_timeout(Some(timeout))
            .map_err(|source| GripperError::Connect { addr, source })?;
        Ok(Self {
            stream,
            addr,
            timeout,
            buf: Vec::new(),
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The reply timeout.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout.max(Duration::from_millis(1));
        // Best effort: a failure here shows up as an error on the next request.
        let _ = self.stream.set_write_timeout(Some(self.timeout));
    }

    fn io_err(&self, command: &str, source: io::Error) -> GripperError {
        if is_closed(&source) {
            GripperError::Closed {
                addr: self.addr,
                command: command.to_string(),
            }
        } else {
            GripperError::Io {
                addr: self.addr,
                command: command.to_string(),
                source,
            }
        }
    }

    /// Throw away bytes that arrived unasked (a late reply to a request that timed out), so the
    /// next reply belongs to the next request. Notices a closed connection early.
    fn discard_stale(&mut self, command: &str) -> Result<(), GripperError> {
        self.buf.clear();
        self.stream
            .set_nonblocking(true)
            .map_err(|e| self.io_err(command, e))?;
        let mut chunk = [0u8; 512];
        let result = loop {
            match self.stream.read(&mut chunk) {
                Ok(0) => {
                    break Err(GripperError::Closed {
                        addr: self.addr,
                        command: command.to_string(),
                    })
                }
                Ok(_) => continue,
                Err(e) if e.kind() == ErrorKind::WouldBlock => break Ok(()),
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => break Err(self.io_err(command, e)),
            }
        };
        self.stream
            .set_nonblocking(false)
            .map_err(|e| self.io_err(command, e))?;
        result
    }

    /// Send one request line and read its reply line (trimmed).
    fn request(&mut self, command: &str) -> Result<String, GripperError> {
        self.discard_stale(command)?;
        let line = format!("{command}\n");
        self.stream
            .write_all(line.as_bytes())
            .map_err(|e| self.io_err(command, e))?;
        self.read_reply(command)
    }

    fn read_reply(&mut self, command: &str) -> Result<String, GripperError> {
        let deadline = Instant::now() + self.timeout;
        let mut chunk = [0u8; 256];
        loop {
            // A complete line?
            while let Some(nl) = self.buf.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = self.buf.drain(..=nl).collect();
                let text = String::from_utf8_lossy(&line).trim().to_string();
                if !text.is_empty() {
                    return Ok(text);
                }
            }
            let pending = String::from_utf8_lossy(&self.buf).trim().to_string();
            if pending == "ack" {
                // A bare `ack`; a newline that follows later is skipped as an empty line.
                self.buf.clear();
                return Ok(pending);
            }
            if self.buf.len() > MAX_REPLY {
                let reply = clip(&pending);
                self.buf.clear();
                return Err(GripperError::UnexpectedReply {
                    addr: self.addr,
                    command: command.to_string(),
                    reply,
                });
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(GripperError::Timeout {
                    addr: self.addr,
                    command: command.to_string(),
                    timeout: self.timeout,
                });
            }
            let mut wait = deadline - now;
            if !pending.is_empty() {
                wait = wait.min(UNTERMINATED_GRACE);
            }
            self.stream
                .set_read_timeout(Some(wait.max(Duration::from_millis(1))))
                .map_err(|e| self.io_err(command, e))?;
            match self.stream.read(&mut chunk) {
                Ok(0) => {
                    return Err(GripperError::Closed {
                        addr: self.addr,
                        command: command.to_string(),
                    })
                }
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if is_timeout(&e) => {
                    if !pending.is_empty() {
                        // Nothing more came: take the unterminated reply as it is.
                        self.buf.clear();
                        return Ok(pending);
                    }
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io_err(command, e)),
            }
        }
    }

    /// `SET` one or more variables; the reply must be `ack`.
    pub fn set_vars(&mut self, vars: &[(&str, u8)]) -> Result<(), GripperError> {
        let mut command = "SET".to_string();
        for (name, value) in vars {
            command.push_str(&format!(" {name} {value}"));
        }
        let reply = self.request(&command)?;
        if reply == "ack" {
            Ok(())
        } else {
            Err(GripperError::UnexpectedReply {
                addr: self.addr,
                command,
                reply: clip(&reply),
            })
        }
    }

    /// `GET VAR`; the reply must be `VAR n` with n in 0…255.
    pub fn get(&mut self, var: &str) -> Result<u8, GripperError> {
        let command = format!("GET {var}");
        let reply = self.request(&command)?;
        let mut words = reply.split_whitespace();
        let unexpected = |reply: &str| GripperError::UnexpectedReply {
            addr: self.addr,
            command: command.clone(),
            reply: clip(reply),
        };
        match (words.next(), words.next(), words.next()) {
            (Some(name), Some(value), None) if name == var => {
                if value.starts_with('?') {
                    return Err(GripperError::Unavailable {
                        addr: self.addr,
                        command: command.clone(),
                        reply: clip(&reply),
                    });
                }
                value.parse::<u8>().map_err(|_| unexpected(&reply))
            }
            _ => Err(unexpected(&reply)),
        }
    }

    /// Activate the gripper (no-op motion-wise if it already is): `SET ACT 1`, wait until
    /// `STA 3` (at most `timeout`), then `SET GTO 1`.
    pub fn activate(&mut self, timeout: Duration) -> Result<(), GripperError> {
        let deadline = Instant::now() + timeout;
        let mut sta = self.get("STA")?;
        if sta != GripperStatus::Active as u8 {
            self.set_vars(&[("ACT", 1)])?;
            loop {
                sta = self.get("STA")?;
                if sta == GripperStatus::Active as u8 {
                    break;
                }
                if Instant::now() >= deadline {
                    return Err(GripperError::ActivationTimeout {
                        addr: self.addr,
                        timeout,
                        last_sta: sta,
                    });
                }
                std::thread::sleep(POLL);
            }
        }
        self.set_vars(&[("GTO", 1)])
    }

    /// Speed and force of the following motions (0…255 each).
    pub fn set_speed_force(&mut self, speed: u8, force: u8) -> Result<(), GripperError> {
        self.set_vars(&[("SPE", speed), ("FOR", force)])
    }

    /// Close (POS 255) or open (POS 0); returns once acknowledged, not when the fingers arrive
    /// (see [`Self::wait_until_stopped`]). Re-asserts `GTO 1` in the same request.
    pub fn command(&mut self, closed: bool) -> Result<(), GripperError> {
        self.move_to(if closed { CLOSED } else { OPEN })
    }

    /// Move toward `position` (0 open … 255 closed).
    pub fn move_to(&mut self, position: u8) -> Result<(), GripperError> {
        self.set_vars(&[("POS", position), ("GTO", 1)])
    }

    /// Finger position (0 open … 255 closed).
    pub fn position(&mut self) -> Result<u8, GripperError> {
        self.get("POS")
    }

    /// Echo of the requested position.
    pub fn requested(&mut self) -> Result<u8, GripperError> {
        self.get("PRE")
    }

    pub fn object(&mut self) -> Result<ObjectStatus, GripperError> {
        let v = self.get("OBJ")?;
        ObjectStatus::from_u8(v).ok_or_else(|| GripperError::UnexpectedReply {
            addr: self.addr,
            command: "GET OBJ".into(),
            reply: format!("OBJ {v}"),
        })
    }

    pub fn status(&mut self) -> Result<GripperStatus, GripperError> {
        let v = self.get("STA")?;
        GripperStatus::from_u8(v).ok_or_else(|| GripperError::UnexpectedReply {
            addr: self.addr,
            command: "GET STA".into(),
            reply: format!("STA {v}"),
        })
    }

    /// Fault code (0 = none).
    pub fn fault(&mut self) -> Result<u8, GripperError> {
        self.get("FLT")
    }

    /// Poll `OBJ` until the fingers stop (at most `timeout`); returns how they stopped.
    pub fn wait_until_stopped(&mut self, timeout: Duration) -> Result<ObjectStatus, GripperError> {
        let deadline = Instant::now() + timeout;
        loop {
            let obj = self.object()?;
            if obj != ObjectStatus::Moving {
                return Ok(obj);
            }
            if Instant::now() >= deadline {
                let position = self.position()?;
                return Err(GripperError::MotionTimeout {
                    addr: self.addr,
                    timeout,
                    position,
                });
            }
            std::thread::sleep(POLL);
        }
    }
}

fn clip(s: &str) -> String {
    const MAX: usize = 80;
    let s = s.trim();
    match s.char_indices().nth(MAX) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_string(),
    }
}

// ---------------------------------------------------------------------------------------------
// Simulator

/// Time from `SET ACT 1` to `STA 3`.
pub const SIM_ACTIVATION_TIME: Duration = Duration::from_millis(50);
/// Full stroke (0 → 255) time at `SPE 255` (s).
pub const SIM_FULL_STROKE_S: f64 = 0.7;
/// Slowest speed as a fraction of the fastest (a 2F-85 moves at 20…150 mm/s).
const SIM_MIN_SPEED_FRACTION: f64 = 20.0 / 150.0;
/// Longest request line the simulator accepts.
const SIM_MAX_LINE: usize = 1024;
/// How often server threads look at the shutdown flag.
const SIM_POLL: Duration = Duration::from_millis(10);

#[derive(Debug)]
struct GripperModel {
    act: u8,
    gto: u8,
    pre: u8,
    spe: u8,
    force: u8,
    atr: u8,
    ard: u8,
    sta: u8,
    flt: u8,
    /// Finger position, 0…255.
    position: f64,
    obj: ObjectStatus,
    activation_started: Option<Instant>,
    /// Position where an object blocks closing fingers.
    object_at: Option<u8>,
    updated: Instant,
}

impl GripperModel {
    fn new() -> Self {
        Self {
            act: 0,
            gto: 0,
            pre: 0,
            spe: 0,
            force: 0,
            atr: 0,
            ard: 0,
            sta: GripperStatus::Reset as u8,
            flt: 0,
            position: 0.0,
            obj: ObjectStatus::AtPosition,
            activation_started: None,
            object_at: None,
            updated: Instant::now(),
        }
    }

    /// Finger speed in position units per second.
    fn rate(&self) -> f64 {
        let f =
            SIM_MIN_SPEED_FRACTION + (1.0 - SIM_MIN_SPEED_FRACTION) * f64::from(self.spe) / 255.0;
        255.0 / SIM_FULL_STROKE_S * f
    }

    /// Advance the model to `now`.
    fn advance(&mut self, now: Instant) {
        let dt = now.saturating_duration_since(self.updated).as_secs_f64();
        self.updated = now;
        if self.sta == GripperStatus::Activating as u8 {
            match self.activation_started {
                Some(t0) if now.saturating_duration_since(t0) >= SIM_ACTIVATION_TIME => {
                    self.sta = GripperStatus::Active as u8;
                    self.activation_started = None;
                    if self.flt == 0x05 {
                        // The delayed action now proceeds.
                        self.flt = 0;
                    }
                }
                Some(_) => {}
                None => self.activation_started = Some(now),
            }
            return;
        }
        if self.sta != GripperStatus::Active as u8 || self.gto == 0 {
            return;
        }
        if matches!(
            self.obj,
            ObjectStatus::DetectedClosing | ObjectStatus::DetectedOpening
        ) {
            // Holding: stays until a new request (which resets `obj`).
            return;
        }
        let target = f64::from(self.pre);
        let step = self.rate() * dt;
        let diff = target - self.position;
        if diff.abs() <= step {
            self.position = target;
        } else {
            self.position += step * diff.signum();
        }
        if let Some(o) = self.object_at {
            let o = f64::from(o);
            if diff > 0.0 && self.position >= o && target > o {
                self.position = o;
                self.obj = ObjectStatus::DetectedClosing;
                return;
            }
        }
        self.obj = if self.position == target {
            ObjectStatus::AtPosition
        } else {
            ObjectStatus::Moving
        };
    }

    /// A new request ends a stop on an object; the next [`Self::advance`] recomputes `obj`.
    fn release_hold(&mut self) {
        if matches!(
            self.obj,
            ObjectStatus::DetectedClosing | ObjectStatus::DetectedOpening
        ) {
            self.obj = ObjectStatus::Moving;
        }
    }

    fn get(&self, var: &str) -> Option<u8> {
        Some(match var {
            "ACT" => self.act,
            "GTO" => self.gto,
            "PRE" => self.pre,
            "SPE" => self.spe,
            "FOR" => self.force,
            "ATR" => self.atr,
            "ARD" => self.ard,
            "STA" => self.sta,
            "FLT" => self.flt,
            "POS" => self.position.round().clamp(0.0, 255.0) as u8,
            "OBJ" => self.obj as u8,
            _ => return None,
        })
    }

    fn set(&mut self, var: &str, value: u8, now: Instant) {
        match var {
            "ACT" => {
                let on = u8::from(value != 0);
                if on == 1 && self.act == 0 {
                    self.sta = GripperStatus::Activating as u8;
                    self.activation_started = Some(now);
                    self.flt = 0;
                } else if on == 0 {
                    self.sta = GripperStatus::Reset as u8;
                    self.activation_started = None;
                    self.gto = 0;
                }
                self.act = on;
            }
            "GTO" => {
                self.gto = u8::from(value != 0);
                if self.gto == 1 {
                    // The real gripper's faults for a motion before activation completes.
                    if self.sta == GripperStatus::Reset as u8 {
                        self.flt = 0x07;
                    } else if self.sta == GripperStatus::Activating as u8 {
                        self.flt = 0x05;
                    }
                }
                self.release_hold();
            }
            "POS" => {
                self.pre = value;
                self.release_hold();
            }
            "SPE" => self.spe = value,
            "FOR" => self.force = value,
            "ATR" => self.atr = u8::from(value != 0),
            "ARD" => self.ard = u8::from(value != 0),
            _ => {}
        }
    }
}

const SETTABLE: [&str; 7] = ["ACT", "GTO", "POS", "SPE", "FOR", "ATR", "ARD"];
const GETTABLE: [&str; 11] = [
    "ACT", "GTO", "PRE", "SPE", "FOR", "ATR", "ARD", "STA", "FLT", "POS", "OBJ",
];

/// The reply to one request line.
fn respond(model: &Mutex<GripperModel>, line: &str) -> String {
    let words: Vec<&str> = line.split_whitespace().collect();
    let now = Instant::now();
    match words.split_first() {
        None => "ERR empty request".into(),
        Some((&"GET", [var])) => {
            if !GETTABLE.contains(var) {
                return format!("ERR unknown variable {}", clip(var));
            }
            let mut m = lock(model);
            m.advance(now);
            match m.get(var) {
                Some(v) => format!("{var} {v}"),
                None => format!("ERR unknown variable {}", clip(var)),
            }
        }
        Some((&"GET", _)) => "ERR GET takes one variable".into(),
        Some((&"SET", pairs)) if !pairs.is_empty() && pairs.len() % 2 == 0 => {
            let mut parsed = Vec::with_capacity(pairs.len() / 2);
            for pair in pairs.chunks_exact(2) {
                let (var, value) = (pair[0], pair[1]);
                if !SETTABLE.contains(&var) {
                    return format!("ERR cannot set {}", clip(var));
                }
                match value.parse::<u8>() {
                    Ok(v) => parsed.push((var, v)),
                    Err(_) => return format!("ERR {var} value {} is not in 0..255", clip(value)),
                }
            }
            let mut m = lock(model);
            m.advance(now);
            for (var, v) in parsed {
                m.set(var, v, now);
            }
            "ack".into()
        }
        Some((&"SET", _)) => "ERR SET takes VAR VALUE pairs".into(),
        Some((cmd, _)) => format!("ERR unknown command {}", clip(cmd)),
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[derive(Debug)]
struct Shared {
    model: Mutex<GripperModel>,
    shutdown: AtomicBool,
    /// Open client connections (clones, for [`RobotiqSimHandle::drop_connections`]) and their
    /// threads.
    clients: Mutex<Vec<(TcpStream, JoinHandle<()>)>>,
}

/// A simulated Robotiq URCap server.
pub struct RobotiqSim;

impl RobotiqSim {
    /// Listen on `bind` (use port 0 for a free one) and serve the URCap protocol from a thread
    /// (one more thread per client), until [`RobotiqSimHandle::shutdown`] or drop.
    pub fn spawn(bind: SocketAddr) -> Result<RobotiqSimHandle, GripperError> {
        let listener =
            TcpListener::bind(bind).map_err(|source| GripperError::Bind { addr: bind, source })?;
        let addr = listener
            .local_addr()
            .map_err(|source| GripperError::Bind { addr: bind, source })?;
        listener
            .set_nonblocking(true)
            .map_err(|source| GripperError::Bind { addr: bind, source })?;
        let shared = Arc::new(Shared {
            model: Mutex::new(GripperModel::new()),
            shutdown: AtomicBool::new(false),
            clients: Mutex::new(Vec::new()),
        });
        let accept_shared = Arc::clone(&shared);
        let accept = std::thread::Builder::new()
            .name("robotiq-sim".into())
            .spawn(move || accept_loop(listener, accept_shared))
            .map_err(|source| GripperError::Bind { addr: bind, source })?;
        Ok(RobotiqSimHandle {
            addr,
            shared,
            accept: Some(accept),
        })
    }
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    while !shared.shutdown.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, _)) => {
                let Ok(clone) = stream.try_clone() else {
                    continue;
                };
                let client_shared = Arc::clone(&shared);
                let spawned = std::thread::Builder::new()
                    .name("robotiq-sim-client".into())
                    .spawn(move || serve_client(stream, client_shared));
                if let Ok(handle) = spawned {
                    let mut clients = lock(&shared.clients);
                    clients.retain(|(_, h)| !h.is_finished());
                    clients.push((clone, handle));
                }
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(SIM_POLL),
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            // Transient accept errors (e.g. a client that reset before accept): keep serving.
            Err(_) => std::thread::sleep(SIM_POLL),
        }
    }
}

fn serve_client(mut stream: TcpStream, shared: Arc<Shared>) {
    if stream.set_nonblocking(false).is_err()
        || stream.set_read_timeout(Some(SIM_POLL)).is_err()
        || stream.set_nodelay(true).is_err()
    {
        return;
    }
    let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 512];
    // Bytes of an over-long line are dropped until its newline.
    let mut skipping = false;
    while !shared.shutdown.load(Ordering::SeqCst) {
        match stream.read(&mut chunk) {
            Ok(0) => return,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if is_timeout(&e) || e.kind() == ErrorKind::Interrupted => continue,
            Err(_) => return,
        }
        let mut replies = String::new();
        while let Some(nl) = buf.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = buf.drain(..=nl).collect();
            if skipping {
                skipping = false;
                continue;
            }
            let text = String::from_utf8_lossy(&line);
            let text = text.trim();
            if text.is_empty() {
                continue;
            }
            replies.push_str(&respond(&shared.model, text));
            replies.push('\n');
        }
        if buf.len() > SIM_MAX_LINE {
            buf.clear();
            if !skipping {
                replies.push_str("ERR line too long\n");
            }
            skipping = true;
        }
        if !replies.is_empty() && stream.write_all(replies.as_bytes()).is_err() {
            return;
        }
    }
}

/// Handle of a running [`RobotiqSim`]; shuts the server down when dropped.
pub struct RobotiqSimHandle {
    addr: SocketAddr,
    shared: Arc<Shared>,
    accept: Option<JoinHandle<()>>,
}

impl RobotiqSimHandle {
    /// The address the server listens on (with the port picked for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Finger position now (0 open … 255 closed).
    pub fn position(&self) -> u8 {
        let mut m = lock(&self.shared.model);
        m.advance(Instant::now());
        m.get("POS").unwrap_or(0)
    }

    /// The requested position (`PRE`).
    pub fn requested(&self) -> u8 {
        lock(&self.shared.model).pre
    }

    /// Object status now.
    pub fn object(&self) -> ObjectStatus {
        let mut m = lock(&self.shared.model);
        m.advance(Instant::now());
        m.obj
    }

    /// Activation status now (`STA`).
    pub fn status(&self) -> u8 {
        let mut m = lock(&self.shared.model);
        m.advance(Instant::now());
        m.sta
    }

    /// Put an object between the fingers: closing motions stop at `position` with
    /// [`ObjectStatus::DetectedClosing`]. `None` removes it.
    pub fn set_object_at(&self, position: Option<u8>) {
        let mut m = lock(&self.shared.model);
        m.advance(Instant::now());
        m.object_at = position;
    }

    /// Number of connected clients.
    pub fn connections(&self) -> usize {
        let mut clients = lock(&self.shared.clients);
        clients.retain(|(_, h)| !h.is_finished());
        clients.len()
    }

    /// Close every client connection (fault injection); new connections are still accepted.
    pub fn drop_connections(&self) {
        let clients: Vec<_> = lock(&self.shared.clients).drain(..).collect();
        for (stream, handle) in clients {
            let _ = stream.shutdown(Shutdown::Both);
            let _ = handle.join();
        }
    }

    /// Stop serving: closes the listener and every connection, and joins the threads.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        if let Some(accept) = self.accept.take() {
            let _ = accept.join();
        }
        self.drop_connections();
    }
}

impl Drop for RobotiqSimHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

impl std::fmt::Debug for RobotiqSimHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RobotiqSimHandle")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Mutex<GripperModel> {
        Mutex::new(GripperModel::new())
    }

    #[test]
    fn action_sign() {
        assert!(closed_from_action(0.7));
        assert!(!closed_from_action(-0.7));
        assert!(!closed_from_action(0.0));
        assert!(!closed_from_action(f64::NAN));
    }

    #[test]
    fn respond_parses_and_refuses() {
        let m = model();
        assert_eq!(respond(&m, "GET STA"), "STA 0");
        assert_eq!(respond(&m, "SET POS 255 SPE 128 FOR 10"), "ack");
        assert_eq!(respond(&m, "GET PRE"), "PRE 255");
        assert_eq!(respond(&m, "GET SPE"), "SPE 128");
        for bad in [
            "GET",
            "GET XYZ",
            "GET POS POS",
            "SET",
            "SET POS",
            "SET POS 256",
            "SET POS -1",
            "SET POS abc",
            "SET STA 3",
            "FOO BAR",
            "get pos",
        ] {
            let r = respond(&m, bad);
            assert!(r.starts_with("ERR "), "{bad}: {r}");
        }
        // A refused multi-variable SET changes nothing.
        assert!(respond(&m, "SET SPE 1 POS 999").starts_with("ERR"));
        assert_eq!(respond(&m, "GET SPE"), "SPE 128");
    }

    #[test]
    fn model_moves_at_the_set_speed() {
        let mut g = GripperModel::new();
        let t0 = Instant::now();
        g.updated = t0;
        g.set("ACT", 1, t0);
        g.advance(t0 + Duration::from_millis(10));
        assert_eq!(g.sta, 1);
        g.advance(t0 + Duration::from_millis(60));
        assert_eq!(g.sta, 3);
        g.set("SPE", 255, t0);
        g.set("GTO", 1, t0);
        g.set("POS", 255, t0);
        let t1 = t0 + Duration::from_millis(60);
        g.advance(t1 + Duration::from_millis(350));
        assert!((g.position - 127.5).abs() < 1.0, "{}", g.position);
        assert_eq!(g.obj, ObjectStatus::Moving);
        g.advance(t1 + Duration::from_millis(710));
        assert_eq!(g.position, 255.0);
        assert_eq!(g.obj, ObjectStatus::AtPosition);
        // Slowest speed: 5.25 s for the stroke.
        g.set("SPE", 0, t1);
        g.set("POS", 0, t1);
        let t2 = t1 + Duration::from_millis(710);
        g.advance(t2 + Duration::from_secs(1));
        assert!(
            (g.position - (255.0 - 255.0 / 5.25)).abs() < 1.0,
            "{}",
            g.position
        );
        // An object stops a closing motion.
        let mut g = GripperModel::new();
        g.sta = 3;
        g.spe = 255;
        g.gto = 1;
        g.object_at = Some(100);
        g.set("POS", 255, t0);
        g.updated = t0;
        g.advance(t0 + Duration::from_secs(1));
        assert_eq!(g.position, 100.0);
        assert_eq!(g.obj, ObjectStatus::DetectedClosing);
    }
}
