//! RTDE over TCP (port 30004), client side: blocking, one [`std::net::TcpStream`] with
//! `TCP_NODELAY`.
//!
//! ```text
//! connect (protocol 2, controller version) → setup_outputs / setup_inputs → start
//!     → recv (output data, text messages) / send_inputs → pause
//! ```
//! After `start`, [`RtdeClient::into_split`] gives an [`RtdeReader`] for the 500 Hz stream and
//! an [`RtdeWriter`] for inputs, to be used from two threads.
//!
//! Text messages from the controller are never dropped: those that arrive while the client
//! waits for a reply are queued and come out of the next [`RtdeClient::recv`], in order with
//! the data packages around them.
use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use super::rtde::{
    check_values, decode, encode, peek_header, ControllerVersion, Direction, Packet, RecipeBook,
    RtdeError, TextLevel, Value, VarType, HEADER_LEN, PROTOCOL_VERSION,
};

/// Most packets kept while waiting for a reply (older data packages are dropped beyond it).
const MAX_PENDING: usize = 4096;

/// A configured output recipe.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputRecipe {
    pub id: u8,
    pub names: Vec<String>,
    pub types: Vec<VarType>,
    /// The frequency asked for.
    pub frequency: f64,
}

impl OutputRecipe {
    /// Position of a variable in the recipe's values.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
}

/// A configured input recipe.
#[derive(Debug, Clone, PartialEq)]
pub struct InputRecipe {
    pub id: u8,
    pub names: Vec<String>,
    pub types: Vec<VarType>,
}

impl InputRecipe {
    pub fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
}

/// What [`RtdeClient::recv`] gives: an output data package (decoded with its recipe's types)
/// or a text message from the controller.
#[derive(Debug, Clone, PartialEq)]
pub enum Received {
    Data {
        recipe_id: u8,
        values: Vec<Value>,
    },
    Text {
        message: String,
        source: String,
        level: TextLevel,
    },
}

/// `now + d`, saturating far in the future instead of overflowing.
fn deadline_after(d: Duration) -> Instant {
    let now = Instant::now();
    now.checked_add(d)
        .unwrap_or_else(|| now + Duration::from_secs(100 * 365 * 86400))
}

fn io_error(e: io::Error, what: &'static str, after: Duration) -> RtdeError {
    match e.kind() {
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => RtdeError::Timeout { what, after },
        io::ErrorKind::UnexpectedEof
        | io::ErrorKind::ConnectionReset
        | io::ErrorKind::ConnectionAborted
        | io::ErrorKind::BrokenPipe
        | io::ErrorKind::NotConnected => RtdeError::Closed { what },
        _ => RtdeError::Io { what, source: e },
    }
}

/// The receiving half: socket, byte buffer, output recipes, packets waiting to be handed out.
#[derive(Debug)]
struct Rx {
    stream: TcpStream,
    buf: Vec<u8>,
    outputs: RecipeBook,
    pending: VecDeque<Received>,
    /// Reply packets that arrived when no request of their type was waiting (skipped).
    unsolicited: u64,
}

impl Rx {
    fn queue(&mut self, r: Received) {
        if self.pending.len() >= MAX_PENDING {
            match self
                .pending
                .iter()
                .position(|p| matches!(p, Received::Data { .. }))
            {
                Some(i) => {
                    self.pending.remove(i);
                }
                None => {
                    self.pending.pop_front();
                }
            }
        }
        self.pending.push_back(r);
    }

    /// Decodes one packet out of the buffer. A malformed packet whose size field is sound is
    /// taken out of the buffer, so the stream stays usable after the error.
    fn take_buffered(&mut self, what: &'static str) -> Result<Option<Packet>, RtdeError> {
        match decode(&self.buf, Direction::FromController, &self.outputs) {
            Ok(Some((p, n))) => {
                self.buf.drain(..n);
                Ok(Some(p))
            }
            Ok(None) => Ok(None),
            Err(e) => {
                if let Some((size, _)) = peek_header(&self.buf) {
                    if size >= HEADER_LEN && size <= self.buf.len() {
                        self.buf.drain(..size);
                    }
                }
                Err(RtdeError::Malformed {
                    what,
                    detail: Box::new(e),
                })
            }
        }
    }

    /// The next packet off the wire, waiting at most `timeout`.
    fn next_packet(&mut self, timeout: Duration, what: &'static str) -> Result<Packet, RtdeError> {
        let deadline = deadline_after(timeout);
        let mut chunk = [0u8; 16 * 1024];
        loop {
            if let Some(p) = self.take_buffered(what)? {
                return Ok(p);
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(RtdeError::Timeout {
                    what,
                    after: timeout,
                });
            }
            // A zero timeout means "block forever" to set_read_timeout; `deadline > now` here.
            self.stream
                .set_read_timeout(Some((deadline - now).max(Duration::from_micros(100))))
                .map_err(|e| RtdeError::Io { what, source: e })?;
            match self.stream.read(&mut chunk) {
                Ok(0) => return Err(RtdeError::Closed { what }),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(io_error(e, what, timeout)),
            }
        }
    }

    /// [`Rx::next_packet`] for a wait of `timeout` that ends at `deadline` and spans several
    /// packets: a timeout names the whole wait, not the part left of it.
    fn next_packet_until(
        &mut self,
        deadline: Instant,
        timeout: Duration,
        what: &'static str,
    ) -> Result<Packet, RtdeError> {
        let left = deadline.saturating_duration_since(Instant::now());
        self.next_packet(left, what).map_err(|e| match e {
            RtdeError::Timeout { what, .. } => RtdeError::Timeout {
                what,
                after: timeout,
            },
            e => e,
        })
    }

    fn recv(&mut self, timeout: Duration) -> Result<Received, RtdeError> {
        const WHAT: &str = "receiving output data";
        if let Some(r) = self.pending.pop_front() {
            return Ok(r);
        }
        let deadline = deadline_after(timeout);
        loop {
            match self.next_packet_until(deadline, timeout, WHAT)? {
                Packet::Data { recipe_id, values } => {
                    return Ok(Received::Data { recipe_id, values })
                }
                Packet::Text {
                    message,
                    source,
                    level,
                } => {
                    return Ok(Received::Text {
                        message,
                        source,
                        level,
                    })
                }
                // A reply no request is waiting for (see `transact_within`): skipped.
                _ => self.unsolicited += 1,
            }
        }
    }
}

/// The sending half.
#[derive(Debug)]
struct Tx {
    stream: TcpStream,
    write_timeout: Duration,
}

impl Tx {
    fn send(&mut self, p: &Packet, what: &'static str) -> Result<(), RtdeError> {
        let bytes = encode(p)?;
        self.stream
            .write_all(&bytes)
            .map_err(|e| io_error(e, what, self.write_timeout))
    }

    fn send_inputs(&mut self, recipe: &InputRecipe, values: &[Value]) -> Result<(), RtdeError> {
        check_values(&recipe.types, values)?;
        self.send(
            &Packet::Data {
                recipe_id: recipe.id,
                values: values.to_vec(),
            },
            "sending input data",
        )
    }

    fn send_text(
        &mut self,
        message: &str,
        source: &str,
        level: TextLevel,
    ) -> Result<(), RtdeError> {
        self.send(
            &Packet::Text {
                message: message.to_owned(),
                source: source.to_owned(),
                level,
            },
            "sending a text message",
        )
    }
}

/// `send_text`, the same on [`RtdeClient`] and its writing half [`RtdeWriter`]: both write
/// through their `tx: Tx`.
macro_rules! send_text_method {
    () => {
        /// Sends a text message to the controller (message and source at most 255 bytes each).
        pub fn send_text(
            &mut self,
            message: &str,
            source: &str,
            level: TextLevel,
        ) -> Result<(), RtdeError> {
            self.tx.send_text(message, source, level)
        }
    };
}

/// A connection to one controller's RTDE interface.
#[derive(Debug)]
pub struct RtdeClient {
    rx: Rx,
    tx: Tx,
    version: ControllerVersion,
    request_timeout: Duration,
    started: bool,
    output_recipes: Vec<OutputRecipe>,
    input_recipes: Vec<InputRecipe>,
}

impl RtdeClient {
    /// Connects, negotiates protocol version 2 (an error if the controller refuses) and reads
    /// the controller version. `timeout` bounds the whole of it, and is the default for later
    /// requests (setup, start, pause) and writes.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, RtdeError> {
        let started_at = Instant::now();
        let timeout = timeout.max(Duration::from_millis(1));
        let stream = TcpStream::connect_timeout(&addr, timeout)
            .map_err(|e| io_error(e, "connecting", timeout))?;
        let io = |e| RtdeError::Io {
            what: "configuring the socket",
            source: e,
        };
        stream.set_nodelay(true).map_err(io)?;
        stream.set_write_timeout(Some(timeout)).map_err(io)?;
        let rx_stream = stream.try_clone().map_err(io)?;
        let mut client = Self {
            rx: Rx {
                stream: rx_stream,
                buf: Vec::new(),
                outputs: RecipeBook::new(),
                pending: VecDeque::new(),
                unsolicited: 0,
            },
            tx: Tx {
                stream,
                write_timeout: timeout,
            },
            version: ControllerVersion {
                major: 0,
                minor: 0,
                bugfix: 0,
                build: 0,
            },
            request_timeout: timeout,
            started: false,
            output_recipes: Vec::new(),
            input_recipes: Vec::new(),
        };
        let left = || {
            timeout
                .saturating_sub(started_at.elapsed())
                .max(Duration::from_millis(1))
        };
        let reply = client.transact_within(
            &Packet::RequestProtocolVersion(PROTOCOL_VERSION),
            "negotiating the protocol version",
            left(),
        )?;
        match reply {
            Packet::ProtocolVersionReply(true) => {}
            Packet::ProtocolVersionReply(false) => {
                return Err(RtdeError::ProtocolRefused(PROTOCOL_VERSION))
            }
            other => {
                return Err(RtdeError::Unexpected {
                    what: "negotiating the protocol version",
                    got: other.kind(),
                })
            }
        }
        let reply = client.transact_within(
            &Packet::GetControllerVersion,
            "reading the controller version",
            left(),
        )?;
        match reply.controller_version() {
            Some(version) => client.version = version,
            None => {
                return Err(RtdeError::Unexpected {
                    what: "reading the controller version",
                    got: reply.kind(),
                })
            }
        }
        Ok(client)
    }

    pub fn controller_version(&self) -> ControllerVersion {
        self.version
    }

    /// How long setup, start and pause wait for their reply.
    pub fn set_request_timeout(&mut self, timeout: Duration) {
        self.request_timeout = timeout.max(Duration::from_millis(1));
    }

    pub fn local_addr(&self) -> Result<SocketAddr, RtdeError> {
        self.tx.stream.local_addr().map_err(|e| RtdeError::Io {
            what: "reading the local address",
            source: e,
        })
    }

    pub fn is_started(&self) -> bool {
        self.started
    }

    /// Reply packets the controller sent that no request was waiting for (skipped, counted).
    pub fn unsolicited_replies(&self) -> u64 {
        self.rx.unsolicited
    }

    pub fn output_recipes(&self) -> &[OutputRecipe] {
        &self.output_recipes
    }

    pub fn input_recipes(&self) -> &[InputRecipe] {
        &self.input_recipes
    }

    /// Sends a request and waits for the packet of the same type coming back; data packages
    /// and text messages arriving meanwhile are queued for `recv`.
    fn transact_within(
        &mut self,
        request: &Packet,
        what: &'static str,
        timeout: Duration,
    ) -> Result<Packet, RtdeError> {
        self.tx.send(request, what)?;
        let want = request.packet_type();
        let deadline = deadline_after(timeout);
        loop {
            match self.rx.next_packet_until(deadline, timeout, what)? {
                Packet::Data { recipe_id, values } => {
                    self.rx.queue(Received::Data { recipe_id, values })
                }
                Packet::Text {
                    message,
                    source,
                    level,
                } => self.rx.queue(Received::Text {
                    message,
                    source,
                    level,
                }),
                p if p.packet_type() == want => return Ok(p),
                // A reply to nothing asked now (a controller may repeat one, or answer a pause
                // late): not this request's answer, so it is skipped.
                _ => self.rx.unsolicited += 1,
            }
        }
    }

    fn transact(&mut self, request: &Packet, what: &'static str) -> Result<Packet, RtdeError> {
        self.transact_within(request, what, self.request_timeout)
    }

    fn check_names(names: &[&str]) -> Result<Vec<String>, RtdeError> {
        if names.is_empty() {
            return Err(RtdeError::Invalid(
                "a recipe needs at least one name".into(),
            ));
        }
        Ok(names.iter().map(|n| (*n).to_owned()).collect())
    }

    /// Sets up an output recipe streamed at `frequency` Hz (the controller caps it at its
    /// control frequency). Every name the controller does not know is named in the error.
    pub fn setup_outputs(
        &mut self,
        names: &[&str],
        frequency: f64,
    ) -> Result<OutputRecipe, RtdeError> {
        const WHAT: &str = "setting up outputs";
        let names = Self::check_names(names)?;
        if !(frequency.is_finite() && frequency > 0.0) {
            return Err(RtdeError::InvalidFrequency(frequency));
        }
        let reply = self.transact(
            &Packet::SetupOutputs {
                frequency,
                names: names.clone(),
            },
            WHAT,
        )?;
        let Packet::SetupOutputsReply { recipe_id, types } = reply else {
            return Err(RtdeError::Unexpected {
                what: WHAT,
                got: reply.kind(),
            });
        };
        check_setup_reply("output", &names, &types)?;
        self.rx.outputs.insert(recipe_id, types.clone())?;
        let recipe = OutputRecipe {
            id: recipe_id,
            names,
            types,
            frequency,
        };
        self.output_recipes.retain(|r| r.id != recipe_id);
        self.output_recipes.push(recipe.clone());
        Ok(recipe)
    }

    /// Sets up an input recipe. Names the controller does not know, and registers another
    /// client owns, are named in the error.
    pub fn setup_inputs(&mut self, names: &[&str]) -> Result<InputRecipe, RtdeError> {
        const WHAT: &str = "setting up inputs";
        let names = Self::check_names(names)?;
        let reply = self.transact(
            &Packet::SetupInputs {
                names: names.clone(),
            },
            WHAT,
        )?;
        let Packet::SetupInputsReply { recipe_id, types } = reply else {
            return Err(RtdeError::Unexpected {
                what: WHAT,
                got: reply.kind(),
            });
        };
        check_setup_reply("input", &names, &types)?;
        let recipe = InputRecipe {
            id: recipe_id,
            names,
            types,
        };
        self.input_recipes.retain(|r| r.id != recipe_id);
        self.input_recipes.push(recipe.clone());
        Ok(recipe)
    }

    /// Starts synchronization: output data starts streaming, inputs are applied.
    pub fn start(&mut self) -> Result<(), RtdeError> {
        match self.transact(&Packet::Start, "starting synchronization")? {
            Packet::StartReply(true) => {
                self.started = true;
                Ok(())
            }
            _ => Err(RtdeError::Refused("start synchronization")),
        }
    }

    /// Pauses synchronization. Data packages already on their way still come out of `recv`.
    pub fn pause(&mut self) -> Result<(), RtdeError> {
        match self.transact(&Packet::Pause, "pausing synchronization")? {
            Packet::PauseReply(true) => {
                self.started = false;
                Ok(())
            }
            _ => Err(RtdeError::Refused("pause synchronization")),
        }
    }

    /// Writes one set of input values (checked against the recipe's count and types).
    pub fn send_inputs(&mut self, recipe: &InputRecipe, values: &[Value]) -> Result<(), RtdeError> {
        if !self.started {
            return Err(RtdeError::NotStarted("sending input data"));
        }
        self.tx.send_inputs(recipe, values)
    }

    send_text_method!();

    /// The next output data package or text message, waiting at most `timeout`.
    pub fn recv(&mut self, timeout: Duration) -> Result<Received, RtdeError> {
        self.rx.recv(timeout)
    }

    /// Splits into a reader (output data, text messages) and a writer (inputs, text messages)
    /// for two threads. Request/reply (setup, start, pause) is no longer possible afterwards.
    pub fn into_split(self) -> Result<(RtdeReader, RtdeWriter), RtdeError> {
        let tx_stream = self.tx.stream.try_clone().map_err(|e| RtdeError::Io {
            what: "splitting the connection",
            source: e,
        })?;
        Ok((
            RtdeReader {
                rx: self.rx,
                output_recipes: self.output_recipes,
            },
            RtdeWriter {
                tx: Tx {
                    stream: tx_stream,
                    write_timeout: self.tx.write_timeout,
                },
                input_recipes: self.input_recipes,
            },
        ))
    }

    /// Closes the connection (both directions).
    pub fn close(self) {
        let _ = self.tx.stream.shutdown(Shutdown::Both);
    }
}

fn check_setup_reply(
    recipe: &'static str,
    names: &[String],
    types: &[VarType],
) -> Result<(), RtdeError> {
    if types.len() != names.len() {
        return Err(RtdeError::SetupMismatch {
            recipe,
            sent: names.len(),
            got: types.len(),
        });
    }
    let pick = |t: VarType| -> Vec<String> {
        names
            .iter()
            .zip(types)
            .filter(|(_, ty)| **ty == t)
            .map(|(n, _)| n.clone())
            .collect()
    };
    let not_found = pick(VarType::NotFound);
    let in_use = pick(VarType::InUse);
    if not_found.is_empty() && in_use.is_empty() {
        Ok(())
    } else {
        Err(RtdeError::SetupRefused {
            recipe,
            not_found,
            in_use,
        })
    }
}

/// The reading half of a split client.
#[derive(Debug)]
pub struct RtdeReader {
    rx: Rx,
    output_recipes: Vec<OutputRecipe>,
}

impl RtdeReader {
    /// The next output data package or text message, waiting at most `timeout`.
    pub fn recv(&mut self, timeout: Duration) -> Result<Received, RtdeError> {
        self.rx.recv(timeout)
    }

    /// Reply packets no request was waiting for (skipped, counted).
    pub fn unsolicited_replies(&self) -> u64 {
        self.rx.unsolicited
    }

    pub fn output_recipes(&self) -> &[OutputRecipe] {
        &self.output_recipes
    }

    /// Closes the connection (both halves).
    pub fn close(&self) {
        let _ = self.rx.stream.shutdown(Shutdown::Both);
    }
}

/// The writing half of a split client.
#[derive(Debug)]
pub struct RtdeWriter {
    tx: Tx,
    input_recipes: Vec<InputRecipe>,
}

impl RtdeWriter {
    /// Writes one set of input values (checked against the recipe's count and types).
    pub fn send_inputs(&mut self, recipe: &InputRecipe, values: &[Value]) -> Result<(), RtdeError> {
        self.tx.send_inputs(recipe, values)
    }

    send_text_method!();

    pub fn input_recipes(&self) -> &[InputRecipe] {
        &self.input_recipes
    }

    /// Closes the connection (both halves).
    pub fn close(&self) {
        let _ = self.tx.stream.shutdown(Shutdown::Both);
    }
}
