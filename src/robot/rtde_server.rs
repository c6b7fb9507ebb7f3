//! The controller side of RTDE, for the controller simulator: an accept thread, and per client
//! a reader thread (requests, input data) and a streamer thread (output recipes on a steady
//! clock). Values come from, and inputs go to, an [`RtdeBackend`].
//!
//! What it does, per client:
//! - negotiation: accepts protocol versions 1 and 2, refuses others; only version 2 is
//!   served beyond negotiation (a version-1 client is closed at its first setup, data or
//!   text packet, with a logged reason);
//! - setup outputs: `NOT_FOUND` for names [`variable_type`] does not know or the backend has no
//!   value for; the recipe is streamed at the requested frequency capped at `max_frequency`
//!   (0 asks for the cap). Deadlines advance by one period each package (`deadline += period`),
//!   so the rate stays right on average; a client more than 50 periods behind skips ahead;
//! - setup inputs: `NOT_FOUND` for names that are not inputs, `IN_USE` for names another
//!   connected client set up; a recipe with either is refused (recipe id 0), otherwise its names
//!   are this client's until it disconnects;
//! - start / pause (start needs a recipe; it starts the output streams); input data packages
//!   are applied to the backend whether started or not, as a controller does (`ur_rtde`'s
//!   `RTDEIOInterface` never sends start);
//! - text messages from the client are kept ([`ServerHandle::texts`]).
//!
//! Nothing a client sends makes it panic: a malformed packet closes that client, after a
//! text message saying why, and the reason is logged ([`ServerHandle::events`]).
//! [`Faults`] breaks things on purpose, for tests.
use std::collections::{HashMap, HashSet, VecDeque};
use std::fmt;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::rtde::{
    decode, encode, is_input, peek_header, variable_type, Direction, Packet, PacketType,
    RecipeBook, RtdeError, TextLevel, Value, VarType, HEADER_LEN,
};

/// The e-Series control frequency.
pub const DEFAULT_MAX_FREQUENCY: f64 = 500.0;
/// Source field of the server's text messages.
pub const TEXT_SOURCE: &str = "RTDE";
/// Clients served at once; more are closed on accept.
const MAX_CLIENTS: usize = 32;
/// Entries kept in the event and text logs (oldest dropped first).
const MAX_LOG: usize = 10_000;
/// How often blocked threads look at the shutdown flag.
const POLL: Duration = Duration::from_millis(50);
/// A client that does not take a packet within this is dropped.
const WRITE_TIMEOUT: Duration = Duration::from_secs(1);
/// A recipe further behind than this many periods skips ahead instead of catching up.
const MAX_BEHIND_PERIODS: u32 = 50;
/// Longest output period (a client may ask for any positive frequency, however small).
const MAX_PERIOD: Duration = Duration::from_secs(3600);

/// Where the simulated controller's variables live.
pub trait RtdeBackend: Send + Sync {
    /// The current value of an output variable; its type must be [`variable_type`]`(name)`.
    /// `None`: not available (the server answers `NOT_FOUND`).
    fn output(&self, name: &str) -> Option<Value>;
    /// A value a client wrote to an input variable (of its [`variable_type`]).
    fn input(&self, name: &str, value: Value);
    /// (major, minor, bugfix, build).
    fn controller_version(&self) -> (u32, u32, u32, u32);
}

/// A text message a client sent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClientText {
    pub peer: SocketAddr,
    pub message: String,
    pub source: String,
    pub level: TextLevel,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn push_bounded<T>(log: &Mutex<VecDeque<T>>, item: T) {
    let mut l = lock(log);
    if l.len() >= MAX_LOG {
        l.pop_front();
    }
    l.push_back(item);
}

fn truncate_utf8(s: &str, max: usize) -> &str {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

fn text_packet(level: TextLevel, message: &str) -> Packet {
    Packet::Text {
        message: truncate_utf8(message, 255).to_owned(),
        source: TEXT_SOURCE.to_owned(),
        level,
    }
}

struct Shared {
    backend: Arc<dyn RtdeBackend>,
    max_frequency: f64,
    shutdown: AtomicBool,
    stalled: AtomicBool,
    malformed_gen: AtomicU64,
    next_session: AtomicU64,
    sessions: Mutex<Vec<Arc<Session>>>,
    /// Input variable → id of the session that owns it.
    owners: Mutex<HashMap<String, u64>>,
    texts: Mutex<VecDeque<ClientText>>,
    events: Mutex<VecDeque<String>>,
}

impl Shared {
    fn event(&self, msg: String) {
        push_bounded(&self.events, msg);
    }

    fn sessions(&self) -> Vec<Arc<Session>> {
        lock(&self.sessions).clone()
    }
}

struct OutputSub {
    id: u8,
    names: Arc<[String]>,
    types: Arc<[VarType]>,
    period: Duration,
    next: Instant,
}

struct Session {
    id: u64,
    peer: SocketAddr,
    /// A clone of the socket, to shut it down from any thread.
    sock: TcpStream,
    writer: Mutex<TcpStream>,
    /// `Shared::malformed_gen` last acted on (read and written under `writer`).
    malformed_seen: AtomicU64,
    /// Synchronization started; flipped under `outputs`, checked under `writer` before a data
    /// package goes out (so none follows a pause reply).
    started: AtomicBool,
    outputs: Mutex<Vec<OutputSub>>,
    wake: Condvar,
    closed: AtomicBool,
}

impl Session {
    fn close(&self) {
        self.closed.store(true, Ordering::SeqCst);
        let _ = self.sock.shutdown(Shutdown::Both);
        let _g = lock(&self.outputs);
        self.wake.notify_all();
    }

    /// Sends one packet (the malformed version of it if a fault asked for one). With
    /// `only_streaming`, a data package is dropped unless synchronization is on.
    fn send(&self, shared: &Shared, p: &Packet, only_streaming: bool) -> Result<(), String> {
        let mut bytes = encode(p).map_err(|e| format!("encoding a {}: {e}", p.kind()))?;
        let mut w = lock(&self.writer);
        if only_streaming && !self.started.load(Ordering::SeqCst) {
            return Ok(());
        }
        let gen = shared.malformed_gen.load(Ordering::SeqCst);
        if self.malformed_seen.swap(gen, Ordering::SeqCst) != gen {
            corrupt(&mut bytes, p);
        }
        w.write_all(&bytes)
            .map_err(|e| format!("sending a {}: {e}", p.kind()))
    }
}

/// Breaks a well-formed packet while keeping its framing: a data package loses its last byte,
/// anything else gains a NUL after its content.
fn corrupt(bytes: &mut Vec<u8>, p: &Packet) {
    if matches!(p, Packet::Data { .. }) && bytes.len() > HEADER_LEN + 1 {
        bytes.pop();
    } else if bytes.len() < u16::MAX as usize {
        bytes.push(0);
    }
    let size = u16::try_from(bytes.len()).unwrap_or(u16::MAX).to_be_bytes();
    bytes[..2].copy_from_slice(&size);
}

/// Switches that break the server on purpose, usable from any thread (clone it).
#[derive(Clone)]
pub struct Faults {
    shared: Arc<Shared>,
}

impl fmt::Debug for Faults {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Faults")
            .field("stalled", &self.is_stalled())
            .finish_non_exhaustive()
    }
}

impl Faults {
    /// Closes every client socket now.
    pub fn drop_connections(&self) {
        for s in self.shared.sessions() {
            self.shared
                .event(format!("client {}: connection dropped (fault)", s.peer));
            s.close();
        }
    }

    /// Stops (`true`) or resumes (`false`) output data on every connection; connections,
    /// replies and text messages carry on.
    pub fn stall(&self, on: bool) {
        self.shared.stalled.store(on, Ordering::SeqCst);
    }

    pub fn is_stalled(&self) -> bool {
        self.shared.stalled.load(Ordering::SeqCst)
    }

    /// The next packet each connected client gets is malformed (framing intact, content not).
    pub fn send_malformed(&self) {
        self.shared.malformed_gen.fetch_add(1, Ordering::SeqCst);
    }

    /// Pushes a text message to every connected client (cut to 255 bytes).
    pub fn send_text(&self, level: TextLevel, message: &str) {
        let p = text_packet(level, message);
        for s in self.shared.sessions() {
            if let Err(e) = s.send(&self.shared, &p, false) {
                self.shared
                    .event(format!("client {}: {e}; closing", s.peer));
                s.close();
            }
        }
    }
}

/// The RTDE server; see the module documentation.
#[derive(Debug)]
pub struct RtdeServer;

impl RtdeServer {
    /// Binds (port 0 for an ephemeral port) and starts serving.
    pub fn spawn(
        bind: SocketAddr,
        backend: Arc<dyn RtdeBackend>,
        max_frequency: f64,
    ) -> Result<ServerHandle, RtdeError> {
        if !(max_frequency.is_finite() && max_frequency > 0.0) {
            return Err(RtdeError::InvalidFrequency(max_frequency));
        }
        let what = "starting the RTDE server";
        let io = |e| RtdeError::Io { what, source: e };
        let listener = TcpListener::bind(bind).map_err(io)?;
        let local_addr = listener.local_addr().map_err(io)?;
        listener.set_nonblocking(true).map_err(io)?;
        let shared = Arc::new(Shared {
            backend,
            max_frequency,
            shutdown: AtomicBool::new(false),
            stalled: AtomicBool::new(false),
            malformed_gen: AtomicU64::new(0),
            next_session: AtomicU64::new(1),
            sessions: Mutex::new(Vec::new()),
            owners: Mutex::new(HashMap::new()),
            texts: Mutex::new(VecDeque::new()),
            events: Mutex::new(VecDeque::new()),
        });
        let s = shared.clone();
        let accept = thread::Builder::new()
            .name("rtde-accept".into())
            .spawn(move || accept_loop(&s, &listener))
            .map_err(io)?;
        Ok(ServerHandle {
            faults: Faults {
                shared: shared.clone(),
            },
            shared,
            local_addr,
            accept: Some(accept),
        })
    }
}

/// A running server; dropping it shuts it down too.
pub struct ServerHandle {
    shared: Arc<Shared>,
    faults: Faults,
    local_addr: SocketAddr,
    accept: Option<JoinHandle<()>>,
}

impl fmt::Debug for ServerHandle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServerHandle")
            .field("local_addr", &self.local_addr)
            .field("clients", &self.client_count())
            .finish_non_exhaustive()
    }
}

impl ServerHandle {
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    pub fn faults(&self) -> &Faults {
        &self.faults
    }

    /// Text messages clients sent, oldest first.
    pub fn texts(&self) -> Vec<ClientText> {
        lock(&self.shared.texts).iter().cloned().collect()
    }

    /// What happened (connections, refusals, closes and why), oldest first.
    pub fn events(&self) -> Vec<String> {
        lock(&self.shared.events).iter().cloned().collect()
    }

    /// Clients connected now.
    pub fn client_count(&self) -> usize {
        lock(&self.shared.sessions).len()
    }

    /// Closes every connection and stops every thread.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

fn accept_loop(shared: &Arc<Shared>, listener: &TcpListener) {
    let mut threads: Vec<JoinHandle<()>> = Vec::new();
    while !shared.shutdown.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, peer)) => {
                let (done, live): (Vec<_>, Vec<_>) =
                    threads.into_iter().partition(|h| h.is_finished());
                threads = live;
                for h in done {
                    let _ = h.join();
                }
                match admit(shared, stream, peer) {
                    Ok(h) => threads.push(h),
                    Err(reason) => shared.event(format!("client {peer}: {reason}")),
                }
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                thread::sleep(Duration::from_millis(5))
            }
            Err(e) => {
                shared.event(format!("accept failed: {e}"));
                thread::sleep(Duration::from_millis(5));
            }
        }
    }
    for s in shared.sessions() {
        s.close();
    }
    for h in threads {
        let _ = h.join();
    }
}

fn admit(
    shared: &Arc<Shared>,
    stream: TcpStream,
    peer: SocketAddr,
) -> Result<JoinHandle<()>, String> {
    let setup = |e: io::Error| format!("setting up the socket: {e}; closing");
    stream.set_nonblocking(false).map_err(setup)?;
    stream.set_nodelay(true).map_err(setup)?;
    stream
        .set_write_timeout(Some(WRITE_TIMEOUT))
        .map_err(setup)?;
    stream.set_read_timeout(Some(POLL)).map_err(setup)?;
    if lock(&shared.sessions).len() >= MAX_CLIENTS {
        return Err(format!("{MAX_CLIENTS} clients connected already; closing"));
    }
    let session = Arc::new(Session {
        id: shared.next_session.fetch_add(1, Ordering::SeqCst),
        peer,
        sock: stream.try_clone().map_err(setup)?,
        writer: Mutex::new(stream.try_clone().map_err(setup)?),
        malformed_seen: AtomicU64::new(shared.malformed_gen.load(Ordering::SeqCst)),
        started: AtomicBool::new(false),
        outputs: Mutex::new(Vec::new()),
        wake: Condvar::new(),
        closed: AtomicBool::new(false),
    });
    lock(&shared.sessions).push(session.clone());
    let (sh, se) = (shared.clone(), session.clone());
    match thread::Builder::new()
        .name(format!("rtde-client-{}", session.id))
        .spawn(move || run_session(&sh, &se, stream))
    {
        Ok(h) => {
            shared.event(format!("client {peer}: connected"));
            Ok(h)
        }
        Err(e) => {
            lock(&shared.sessions).retain(|s| s.id != session.id);
            Err(format!("spawning its thread: {e}; closing"))
        }
    }
}

fn run_session(shared: &Arc<Shared>, session: &Arc<Session>, stream: TcpStream) {
    let (sh, se) = (shared.clone(), session.clone());
    let streamer = thread::Builder::new()
        .name(format!("rtde-stream-{}", session.id))
        .spawn(move || {
            // A controller streams in real time: best effort on a shared machine.
            let _ =
                crate::robot::priority::make_realtime(crate::robot::priority::SERVO_RT_PRIORITY);
            stream_loop(&sh, &se)
        });
    let _ = crate::robot::priority::make_realtime(crate::robot::priority::SERVO_RT_PRIORITY);
    let reason = match streamer {
        Ok(_) => read_loop(shared, session, stream),
        Err(ref e) => format!("spawning its streamer thread: {e}; closing"),
    };
    shared.event(format!("client {}: {reason}", session.peer));
    session.close();
    if let Ok(h) = streamer {
        let _ = h.join();
    }
    lock(&shared.owners).retain(|_, owner| *owner != session.id);
    lock(&shared.sessions).retain(|s| s.id != session.id);
}

/// Per-connection state only the reader thread touches.
struct Conn {
    protocol: Option<u16>,
    inputs: RecipeBook,
    input_names: HashMap<u8, Vec<String>>,
    next_input_id: u16,
    next_output_id: u16,
}

/// Reads and handles the client's packets until the connection ends; returns why it ended.
fn read_loop(shared: &Shared, session: &Session, mut stream: TcpStream) -> String {
    let mut conn = Conn {
        protocol: None,
        inputs: RecipeBook::new(),
        input_names: HashMap::new(),
        next_input_id: 1,
        next_output_id: 1,
    };
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 16 * 1024];
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
            return "server shut down; closed".into();
        }
        if session.closed.load(Ordering::SeqCst) {
            return "closed by the server".into();
        }
        match stream.read(&mut chunk) {
            Ok(0) if session.closed.load(Ordering::SeqCst) => return "closed by the server".into(),
            Ok(0) => return "the client closed the connection".into(),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(e) => return format!("read failed: {e}; closed"),
        }
        loop {
            if conn.protocol == Some(1) {
                if let Some((_, ty)) = peek_header(&buf) {
                    let v2_only = [
                        PacketType::SetupOutputs,
                        PacketType::SetupInputs,
                        PacketType::DataPackage,
                        PacketType::TextMessage,
                    ];
                    if let Some(t) = PacketType::from_u8(ty).filter(|t| v2_only.contains(t)) {
                        return format!(
                            "{} under protocol version 1 is not supported; closing",
                            t.name()
                        );
                    }
                }
            }
            match decode(&buf, Direction::ToController, &conn.inputs) {
                Ok(Some((p, n))) => {
                    buf.drain(..n);
                    if let Err(reason) = handle(shared, session, &mut conn, p) {
                        return reason;
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    let reason = format!("malformed packet ({e}); closing");
                    let _ = session.send(shared, &text_packet(TextLevel::Error, &reason), false);
                    return reason;
                }
            }
        }
    }
}

fn handle(shared: &Shared, session: &Session, conn: &mut Conn, p: Packet) -> Result<(), String> {
    let reply = match p {
        Packet::RequestProtocolVersion(v) => {
            let ok = v == 1 || v == 2;
            if ok {
                conn.protocol = Some(v);
            } else {
                shared.event(format!(
                    "client {}: refused protocol version {v}",
                    session.peer
                ));
            }
            Packet::ProtocolVersionReply(ok)
        }
        Packet::GetControllerVersion => {
            let (major, minor, bugfix, build) = shared.backend.controller_version();
            Packet::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            }
        }
        Packet::Text {
            message,
            source,
            level,
        } => {
            push_bounded(
                &shared.texts,
                ClientText {
                    peer: session.peer,
                    message,
                    source,
                    level,
                },
            );
            return Ok(());
        }
        Packet::SetupOutputs { frequency, names } => {
            setup_outputs(shared, session, conn, frequency, names)
        }
        Packet::SetupInputs { names } => setup_inputs(shared, session, conn, names),
        Packet::Start => {
            let ok = !lock(&session.outputs).is_empty() || !conn.inputs.is_empty();
            if !ok {
                shared.event(format!(
                    "client {}: start refused: no recipe set up",
                    session.peer
                ));
            }
            // Reply first, so that the reply comes before the first data package.
            session.send(shared, &Packet::StartReply(ok), false)?;
            if ok {
                let mut outs = lock(&session.outputs);
                let now = Instant::now();
                for o in outs.iter_mut() {
                    o.next = now;
                }
                session.started.store(true, Ordering::SeqCst);
                drop(outs);
                session.wake.notify_all();
            }
            return Ok(());
        }
        Packet::Pause => {
            {
                let _outs = lock(&session.outputs);
                session.started.store(false, Ordering::SeqCst);
            }
            Packet::PauseReply(true)
        }
        Packet::Data { recipe_id, values } => {
            apply_inputs(shared, conn, recipe_id, values);
            return Ok(());
        }
        // Decoding towards the controller gives requests only; anything else is a bug there.
        other => {
            return Err(format!(
                "unexpected {} from a client; closing",
                other.kind()
            ))
        }
    };
    session
        .send(shared, &reply, false)
        .map_err(|e| format!("{e}; closing"))
}

fn next_id(counter: &mut u16) -> Option<u8> {
    let id = u8::try_from(*counter).ok()?;
    *counter += 1;
    Some(id)
}

fn setup_outputs(
    shared: &Shared,
    session: &Session,
    conn: &mut Conn,
    frequency: f64,
    names: Vec<String>,
) -> Packet {
    let types: Vec<VarType> = names
        .iter()
        .map(|n| match variable_type(n) {
            Some(t) if shared.backend.output(n).is_some() => t,
            _ => VarType::NotFound,
        })
        .collect();
    if names.is_empty() || types.contains(&VarType::NotFound) {
        shared.event(format!(
            "client {}: output recipe refused: {}",
            session.peer,
            refused_names(&names, &types)
        ));
        return Packet::SetupOutputsReply {
            recipe_id: 0,
            types,
        };
    }
    let Some(id) = next_id(&mut conn.next_output_id) else {
        let _ = session.send(
            shared,
            &text_packet(
                TextLevel::Error,
                "no more output recipes on this connection",
            ),
            false,
        );
        return Packet::SetupOutputsReply {
            recipe_id: 0,
            types: Vec::new(),
        };
    };
    let hz = if frequency > 0.0 && frequency <= shared.max_frequency {
        frequency
    } else {
        shared.max_frequency
    };
    let sub = OutputSub {
        id,
        names: names.into(),
        types: types.clone().into(),
        period: Duration::try_from_secs_f64(1.0 / hz)
            .unwrap_or(MAX_PERIOD)
            .min(MAX_PERIOD),
        next: Instant::now(),
    };
    lock(&session.outputs).push(sub);
    session.wake.notify_all();
    Packet::SetupOutputsReply {
        recipe_id: id,
        types,
    }
}

fn refused_names(names: &[String], types: &[VarType]) -> String {
    if names.is_empty() {
        return "no names".into();
    }
    names
        .iter()
        .zip(types)
        .filter(|(_, t)| !t.is_data())
        .map(|(n, t)| format!("{n} {t}"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn setup_inputs(shared: &Shared, session: &Session, conn: &mut Conn, names: Vec<String>) -> Packet {
    let mut owners = lock(&shared.owners);
    let types: Vec<VarType> = names
        .iter()
        .map(|n| match variable_type(n) {
            Some(_) if !is_input(n) => VarType::NotFound,
            None => VarType::NotFound,
            Some(_) if owners.get(n).is_some_and(|o| *o != session.id) => VarType::InUse,
            Some(t) => t,
        })
        .collect();
    if names.is_empty() || types.iter().any(|t| !t.is_data()) {
        drop(owners);
        shared.event(format!(
            "client {}: input recipe refused: {}",
            session.peer,
            refused_names(&names, &types)
        ));
        return Packet::SetupInputsReply {
            recipe_id: 0,
            types,
        };
    }
    let Some(id) = next_id(&mut conn.next_input_id) else {
        drop(owners);
        let _ = session.send(
            shared,
            &text_packet(TextLevel::Error, "no more input recipes on this connection"),
            false,
        );
        return Packet::SetupInputsReply {
            recipe_id: 0,
            types: Vec::new(),
        };
    };
    for n in &names {
        owners.insert(n.clone(), session.id);
    }
    drop(owners);
    // The types all carry data (checked above), so insert cannot fail.
    let _ = conn.inputs.insert(id, types.clone());
    conn.input_names.insert(id, names);
    Packet::SetupInputsReply {
        recipe_id: id,
        types,
    }
}

fn apply_inputs(shared: &Shared, conn: &mut Conn, recipe_id: u8, values: Vec<Value>) {
    // Applied whether or not the client sent start: a controller does (ur_rtde's
    // RTDEIOInterface sets up its input recipes and writes without ever starting).
    // decode() found the recipe in `conn.inputs`, so its names are there too.
    if let Some(names) = conn.input_names.get(&recipe_id) {
        for (n, v) in names.iter().zip(values) {
            shared.backend.input(n, v);
        }
    }
}

/// Sends each output recipe at its frequency while started.
fn stream_loop(shared: &Shared, session: &Session) {
    let mut warned: HashSet<String> = HashSet::new();
    let mut outs = lock(&session.outputs);
    loop {
        if session.closed.load(Ordering::SeqCst) || shared.shutdown.load(Ordering::SeqCst) {
            return;
        }
        if !session.started.load(Ordering::SeqCst) || outs.is_empty() {
            outs = wait(&session.wake, outs, POLL);
            continue;
        }
        let now = Instant::now();
        let Some(sub) = outs.iter_mut().min_by_key(|o| o.next) else {
            continue;
        };
        if sub.next > now {
            let d = sub.next - now;
            outs = wait(&session.wake, outs, d);
            continue;
        }
        sub.next += sub.period;
        if now.saturating_duration_since(sub.next) > sub.period * MAX_BEHIND_PERIODS {
            sub.next = now + sub.period;
        }
        if shared.stalled.load(Ordering::SeqCst) {
            continue;
        }
        let (id, names, types) = (sub.id, sub.names.clone(), sub.types.clone());
        drop(outs);
        let values = names
            .iter()
            .zip(types.iter())
            .map(|(n, t)| output_value(shared, session, &mut warned, n, *t))
            .collect();
        let p = Packet::Data {
            recipe_id: id,
            values,
        };
        if let Err(e) = session.send(shared, &p, true) {
            shared.event(format!("client {}: {e}; closing", session.peer));
            session.close();
            return;
        }
        outs = lock(&session.outputs);
    }
}

fn wait<'a, T>(cv: &Condvar, g: MutexGuard<'a, T>, d: Duration) -> MutexGuard<'a, T> {
    match cv.wait_timeout(g, d) {
        Ok((g, _)) => g,
        Err(e) => e.into_inner().0,
    }
}

/// The backend's value, or zero (logged once per name) if it has none or one of the wrong type.
fn output_value(
    shared: &Shared,
    session: &Session,
    warned: &mut HashSet<String>,
    name: &str,
    ty: VarType,
) -> Value {
    match shared.backend.output(name) {
        Some(v) if v.var_type() == ty => v,
        other => {
            if warned.insert(name.to_owned()) {
                let got = other.map_or("nothing".to_owned(), |v| v.var_type().to_string());
                shared.event(format!(
                    "client {}: backend gave {got} for {name} ({ty}); sending zero",
                    session.peer
                ));
            }
            Value::zero(ty).unwrap_or(Value::F64(0.0))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::rtde::RecipeBook;

    #[test]
    fn corrupt_packets_never_decode() {
        let mut book = RecipeBook::new();
        book.insert(1, vec![VarType::Double, VarType::Int32])
            .unwrap();
        let packets = [
            Packet::ProtocolVersionReply(true),
            Packet::ControllerVersion {
                major: 5,
                minor: 11,
                bugfix: 1,
                build: 108,
            },
            text_packet(TextLevel::Info, "hello"),
            Packet::SetupOutputsReply {
                recipe_id: 1,
                types: vec![VarType::Double],
            },
            Packet::SetupInputsReply {
                recipe_id: 1,
                types: vec![],
            },
            Packet::StartReply(true),
            Packet::PauseReply(false),
            Packet::Data {
                recipe_id: 1,
                values: vec![Value::F64(1.0), Value::I32(2)],
            },
        ];
        for p in packets {
            let mut b = encode(&p).unwrap();
            assert!(decode(&b, Direction::FromController, &book)
                .unwrap()
                .is_some());
            corrupt(&mut b, &p);
            let (size, _) = peek_header(&b).unwrap();
            assert_eq!(size, b.len(), "framing kept for {p:?}");
            assert!(
                decode(&b, Direction::FromController, &book).is_err(),
                "{p:?}"
            );
        }
    }

    #[test]
    fn text_is_cut_at_a_char_boundary() {
        let s = "é".repeat(200); // 400 bytes
        let cut = truncate_utf8(&s, 255);
        assert_eq!(cut.len(), 254);
        assert!(encode(&text_packet(TextLevel::Info, &s)).is_ok());
        assert_eq!(truncate_utf8("abc", 255), "abc");
    }
}
