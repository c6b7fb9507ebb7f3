//! RTDE client against the RTDE server on loopback: negotiation, recipes, streaming, inputs,
//! text messages and every fault. Each test has its own server on an ephemeral port and is
//! bounded in time (every wait has a deadline).
use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use fram::robot::rtde::{
    decode, encode, ControllerVersion, Direction, Packet, RecipeBook, RtdeError, TextLevel, Value,
    VarType,
};
use fram::robot::{
    Received, RtdeBackend, RtdeClient, RtdeServer, ServerHandle, DEFAULT_MAX_FREQUENCY,
};

const T: Duration = Duration::from_secs(2);

/// The registers of the contract in `robot/mod.rs`.
const CONTRACT_INPUTS: [&str; 8] = [
    "input_double_register_24",
    "input_double_register_25",
    "input_double_register_26",
    "input_double_register_27",
    "input_double_register_28",
    "input_double_register_29",
    "input_int_register_24",
    "input_int_register_25",
];

struct Toy {
    t0: Instant,
    vars: Mutex<HashMap<String, Value>>,
}

impl Toy {
    fn new() -> Arc<Self> {
        let mut vars = HashMap::new();
        vars.insert(
            "actual_q".into(),
            Value::V6([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]),
        );
        vars.insert(
            "actual_TCP_pose".into(),
            Value::V6([0.4, 0.1, 0.3, 0.0, 3.1, 0.0]),
        );
        vars.insert("robot_mode".into(), Value::I32(7));
        vars.insert("joint_mode".into(), Value::V6I32([253; 6]));
        vars.insert("runtime_state".into(), Value::U32(2));
        vars.insert("speed_scaling".into(), Value::F64(1.0));
        vars.insert("output_int_register_24".into(), Value::I32(1));
        vars.insert("actual_digital_input_bits".into(), Value::U64(5));
        Arc::new(Self {
            t0: Instant::now(),
            vars: Mutex::new(vars),
        })
    }

    fn get(&self, name: &str) -> Option<Value> {
        self.vars.lock().unwrap().get(name).copied()
    }
}

impl RtdeBackend for Toy {
    fn output(&self, name: &str) -> Option<Value> {
        if name == "timestamp" {
            return Some(Value::F64(self.t0.elapsed().as_secs_f64()));
        }
        self.get(name)
    }
    fn input(&self, name: &str, value: Value) {
        self.vars.lock().unwrap().insert(name.to_owned(), value);
    }
    fn controller_version(&self) -> (u32, u32, u32, u32) {
        (5, 11, 1, 108)
    }
}

fn server() -> (ServerHandle, Arc<Toy>) {
    let toy = Toy::new();
    let addr: SocketAddr = "127.0.0.1:0".parse().unwrap();
    let s = RtdeServer::spawn(addr, toy.clone(), DEFAULT_MAX_FREQUENCY).unwrap();
    (s, toy)
}

fn connect(s: &ServerHandle) -> RtdeClient {
    RtdeClient::connect(s.local_addr(), T).unwrap()
}

/// The next data package's values, skipping text messages.
fn next_data(c: &mut RtdeClient) -> (u8, Vec<Value>) {
    let deadline = Instant::now() + T;
    while Instant::now() < deadline {
        match c.recv(T).unwrap() {
            Received::Data { recipe_id, values } => return (recipe_id, values),
            Received::Text { .. } => {}
        }
    }
    panic!("no data package within {T:?}");
}

/// Polls `f` until it is true or `within` passes.
fn eventually(within: Duration, mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + within;
    while Instant::now() < deadline {
        if f() {
            return true;
        }
        thread::sleep(Duration::from_millis(5));
    }
    f()
}

/// A started client streaming timestamp + actual_q at 500 Hz.
fn streaming(s: &ServerHandle) -> RtdeClient {
    let mut c = connect(s);
    c.setup_outputs(&["timestamp", "actual_q"], 500.0).unwrap();
    c.start().unwrap();
    next_data(&mut c);
    c
}

fn raw(s: &ServerHandle) -> TcpStream {
    let t = TcpStream::connect(s.local_addr()).unwrap();
    t.set_read_timeout(Some(T)).unwrap();
    t
}

/// Reads one packet from the controller on a raw socket.
fn raw_reply(t: &mut TcpStream) -> Packet {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let book = RecipeBook::new();
    loop {
        if let Some((p, _)) = decode(&buf, Direction::FromController, &book).unwrap() {
            return p;
        }
        let n = t.read(&mut chunk).unwrap();
        assert!(n > 0, "closed before a reply");
        buf.extend_from_slice(&chunk[..n]);
    }
}

#[test]
fn negotiation_and_controller_version() {
    let (s, _) = server();
    let c = connect(&s);
    assert_eq!(
        c.controller_version(),
        ControllerVersion {
            major: 5,
            minor: 11,
            bugfix: 1,
            build: 108
        }
    );
    assert_eq!(c.controller_version().to_string(), "5.11.1.108");

    // The server accepts versions 1 and 2 and refuses others.
    for (v, ok) in [(3u16, false), (0, false), (1, true), (2, true)] {
        let mut t = raw(&s);
        t.write_all(&encode(&Packet::RequestProtocolVersion(v)).unwrap())
            .unwrap();
        assert_eq!(raw_reply(&mut t), Packet::ProtocolVersionReply(ok), "v{v}");
    }
    assert!(s
        .events()
        .iter()
        .any(|e| e.contains("refused protocol version 3")));
    s.shutdown();
}

/// A fake controller: accepts one connection and answers with `reply` (or stays silent).
fn fake_controller(reply: Option<Packet>) -> (SocketAddr, thread::JoinHandle<()>) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let h = thread::spawn(move || {
        let (mut t, _) = l.accept().unwrap();
        t.set_read_timeout(Some(T)).unwrap();
        let mut req = [0u8; 5];
        t.read_exact(&mut req).unwrap();
        assert_eq!(req, [0, 5, b'V', 0, 2]);
        if let Some(r) = reply {
            t.write_all(&encode(&r).unwrap()).unwrap();
        }
        // Keep the socket open until the client gives up.
        let mut rest = [0u8; 64];
        let _ = t.read(&mut rest);
    });
    (addr, h)
}

#[test]
fn client_reports_refusal_timeout_and_garbage() {
    let (addr, h) = fake_controller(Some(Packet::ProtocolVersionReply(false)));
    let e = RtdeClient::connect(addr, T).unwrap_err();
    assert!(matches!(e, RtdeError::ProtocolRefused(2)), "{e}");
    h.join().unwrap();

    let (addr, h) = fake_controller(None);
    let t0 = Instant::now();
    let e = RtdeClient::connect(addr, Duration::from_millis(300)).unwrap_err();
    assert!(matches!(e, RtdeError::Timeout { .. }), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(2));
    assert!(e.to_string().contains("negotiating"), "{e}");
    h.join().unwrap();

    // A reply with an extra byte: Malformed, naming what the client was doing.
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let h = thread::spawn(move || {
        let (mut t, _) = l.accept().unwrap();
        let mut req = [0u8; 5];
        t.read_exact(&mut req).unwrap();
        t.write_all(&[0, 5, b'V', 1, 0]).unwrap();
        let mut rest = [0u8; 64];
        let _ = t.read(&mut rest);
    });
    let e = RtdeClient::connect(addr, T).unwrap_err();
    assert!(matches!(e, RtdeError::Malformed { .. }), "{e}");
    assert!(e.to_string().contains("negotiating"), "{e}");
    h.join().unwrap();

    // Nobody listening.
    let addr = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    assert!(RtdeClient::connect(addr, T).is_err());
}

#[test]
fn output_recipe_reports_not_found_by_name() {
    let (s, _) = server();
    let mut c = connect(&s);
    let e = c
        .setup_outputs(
            &[
                "timestamp",
                "no_such_variable",
                "tool_temperature",
                "actual_q",
            ],
            125.0,
        )
        .unwrap_err();
    match &e {
        RtdeError::SetupRefused {
            not_found, in_use, ..
        } => {
            // One the table does not know, one the backend has no value for.
            assert_eq!(not_found, &["no_such_variable", "tool_temperature"]);
            assert!(in_use.is_empty());
        }
        other => panic!("{other}"),
    }
    let msg = e.to_string();
    assert!(
        msg.contains("no_such_variable") && msg.contains("tool_temperature"),
        "{msg}"
    );
    assert!(!msg.contains("actual_q"), "{msg}");

    let r = c
        .setup_outputs(
            &[
                "timestamp",
                "actual_q",
                "robot_mode",
                "joint_mode",
                "runtime_state",
            ],
            125.0,
        )
        .unwrap();
    assert_eq!(
        r.types,
        [
            VarType::Double,
            VarType::Vector6d,
            VarType::Int32,
            VarType::Vector6Int32,
            VarType::Uint32
        ]
    );
    assert_eq!(r.index("robot_mode"), Some(2));
    c.start().unwrap();
    let (id, v) = next_data(&mut c);
    assert_eq!(id, r.id);
    assert_eq!(v[2], Value::I32(7));
    assert_eq!(v[3], Value::V6I32([253; 6]));
    assert!(matches!(
        c.setup_outputs(&[], 1.0),
        Err(RtdeError::Invalid(_))
    ));
    assert!(matches!(
        c.setup_outputs(&["timestamp"], f64::NAN),
        Err(RtdeError::InvalidFrequency(_))
    ));
}

#[test]
fn input_recipe_in_use_by_a_second_client() {
    let (s, _) = server();
    let mut a = connect(&s);
    let ra = a.setup_inputs(&CONTRACT_INPUTS).unwrap();
    assert_eq!(ra.types[..6], [VarType::Double; 6]);
    assert_eq!(ra.types[6..], [VarType::Int32; 2]);
    // The same client may set the same registers up again.
    a.setup_inputs(&["input_int_register_24"]).unwrap();

    let mut b = connect(&s);
    let e = b
        .setup_inputs(&["input_int_register_30", "input_int_register_24", "actual_q"])
        .unwrap_err();
    match &e {
        RtdeError::SetupRefused {
            not_found, in_use, ..
        } => {
            assert_eq!(in_use, &["input_int_register_24"]);
            // actual_q is an output: not an input the controller knows.
            assert_eq!(not_found, &["actual_q"]);
        }
        other => panic!("{other}"),
    }
    assert!(e.to_string().contains("input_int_register_24"));
    // The refused recipe claimed nothing: a third client can take register 30.
    let mut c3 = connect(&s);
    c3.setup_inputs(&["input_int_register_30"]).unwrap();

    // When the owner goes, its registers are free again.
    a.close();
    assert!(eventually(T, || b
        .setup_inputs(&["input_int_register_24"])
        .is_ok()));
}

#[test]
fn streams_at_500_hz() {
    let (s, _) = server();
    let mut c = connect(&s);
    let r = c
        .setup_outputs(&["timestamp", "actual_q", "robot_mode"], 500.0)
        .unwrap();
    c.start().unwrap();
    next_data(&mut c);
    let t0 = Instant::now();
    let mut n = 0;
    let mut last = f64::NEG_INFINITY;
    while t0.elapsed() < Duration::from_millis(500) {
        let (id, v) = next_data(&mut c);
        assert_eq!(id, r.id);
        assert_eq!(v.len(), 3);
        let ts = v[0].as_f64().unwrap();
        assert!(ts > last, "timestamps must increase: {ts} after {last}");
        last = ts;
        assert!(v[1].as_v6().is_some());
        n += 1;
    }
    assert!(n >= 200, "{n} packages in 0.5 s");
    assert!(n <= 400, "{n} packages in 0.5 s at 500 Hz");

    // Pause: once the reply is in, the stream stops (after what was queued).
    c.pause().unwrap();
    loop {
        match c.recv(Duration::from_millis(100)) {
            Ok(_) => {}
            Err(RtdeError::Timeout { .. }) => break,
            Err(e) => panic!("{e}"),
        }
    }
    c.start().unwrap();
    next_data(&mut c);
}

#[test]
fn input_writes_reach_the_backend() {
    let (s, toy) = server();
    let mut c = connect(&s);
    c.setup_outputs(&["timestamp"], 100.0).unwrap();
    let r = c.setup_inputs(&CONTRACT_INPUTS).unwrap();
    let mut values: Vec<Value> = [0.45, -0.1, 0.3, 0.0, 3.1, 0.01]
        .into_iter()
        .map(Value::F64)
        .collect();
    values.push(Value::I32(1));
    values.push(Value::I32(41));
    // Not started yet: the client refuses.
    assert!(matches!(
        c.send_inputs(&r, &values),
        Err(RtdeError::NotStarted(_))
    ));
    c.start().unwrap();
    // Checked against the recipe before anything is sent.
    assert!(matches!(
        c.send_inputs(&r, &values[..7]),
        Err(RtdeError::ValueCount {
            expected: 8,
            got: 7
        })
    ));
    let mut wrong = values.clone();
    wrong[6] = Value::F64(1.0);
    assert!(matches!(
        c.send_inputs(&r, &wrong),
        Err(RtdeError::ValueType { index: 6, .. })
    ));

    // Split: one thread reads the stream, the main thread writes.
    let (mut reader, mut writer) = c.into_split().unwrap();
    let read = thread::spawn(move || {
        let mut n = 0;
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(300) {
            if let Received::Data { .. } = reader.recv(T).unwrap() {
                n += 1;
            }
        }
        n
    });
    for seq in 41..=45 {
        values[7] = Value::I32(seq);
        writer.send_inputs(&r, &values).unwrap();
        thread::sleep(Duration::from_millis(20));
    }
    assert!(eventually(T, || toy.get("input_int_register_25")
        == Some(Value::I32(45))));
    assert_eq!(toy.get("input_double_register_24"), Some(Value::F64(0.45)));
    assert_eq!(toy.get("input_double_register_28"), Some(Value::F64(3.1)));
    assert_eq!(toy.get("input_int_register_24"), Some(Value::I32(1)));
    assert!(read.join().unwrap() > 10);
}

#[test]
fn text_messages_both_ways() {
    let (s, _) = server();
    let mut c = streaming(&s);
    s.faults().send_text(TextLevel::Warning, "protective stop");
    let deadline = Instant::now() + T;
    let mut got = None;
    while Instant::now() < deadline && got.is_none() {
        if let Received::Text {
            message,
            source,
            level,
        } = c.recv(T).unwrap()
        {
            got = Some((message, source, level));
        }
    }
    let (message, source, level) = got.expect("text message from the controller");
    assert_eq!(message, "protective stop");
    assert_eq!(source, "RTDE");
    assert_eq!(level, TextLevel::Warning);

    c.send_text("hello controller", "fram-deploy", TextLevel::Info)
        .unwrap();
    assert!(eventually(T, || !s.texts().is_empty()));
    let t = &s.texts()[0];
    assert_eq!(t.message, "hello controller");
    assert_eq!(t.source, "fram-deploy");
    assert_eq!(t.level, TextLevel::Info);
    assert_eq!(t.peer, c.local_addr().unwrap());
    assert!(matches!(
        c.send_text(&"x".repeat(256), "s", TextLevel::Info),
        Err(RtdeError::TextTooLong { .. })
    ));
}

#[test]
fn text_messages_during_a_request_are_kept() {
    let (s, _) = server();
    let mut c = connect(&s);
    s.faults().send_text(TextLevel::Info, "first");
    s.faults().send_text(TextLevel::Error, "second");
    // The texts arrive while the client waits for the setup reply; recv hands them out later.
    c.setup_outputs(&["timestamp"], 10.0).unwrap();
    let mut texts = Vec::new();
    while texts.len() < 2 {
        match c.recv(T).unwrap() {
            Received::Text { message, .. } => texts.push(message),
            Received::Data { .. } => panic!("no data before start"),
        }
    }
    assert_eq!(texts, ["first", "second"]);
}

#[test]
fn fault_drop_gives_closed_within_1s() {
    let (s, _) = server();
    let mut c = streaming(&s);
    assert!(eventually(T, || s.client_count() == 1));
    let t0 = Instant::now();
    s.faults().drop_connections();
    let e = loop {
        match c.recv(Duration::from_millis(500)) {
            Ok(_) => assert!(t0.elapsed() < Duration::from_secs(1), "still streaming"),
            Err(e) => break e,
        }
    };
    assert!(matches!(e, RtdeError::Closed { .. }), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(1));
    assert!(eventually(T, || s.client_count() == 0));
    // The server takes new clients afterwards.
    let mut c2 = streaming(&s);
    next_data(&mut c2);
}

#[test]
fn fault_stall_times_out_then_resumes() {
    let (s, _) = server();
    let mut c = streaming(&s);
    s.faults().stall(true);
    assert!(s.faults().is_stalled());
    // What was on its way still comes; then nothing.
    let deadline = Instant::now() + T;
    let e = loop {
        assert!(Instant::now() < deadline, "stream did not stall");
        match c.recv(Duration::from_millis(100)) {
            Ok(_) => {}
            Err(e) => break e,
        }
    };
    match e {
        RtdeError::Timeout { after, .. } => assert_eq!(after, Duration::from_millis(100)),
        e => panic!("{e}"),
    }
    // The connection is still there.
    assert_eq!(s.client_count(), 1);
    s.faults().stall(false);
    next_data(&mut c);
}

#[test]
fn fault_malformed_gives_malformed_then_recovers() {
    let (s, _) = server();
    let mut c = streaming(&s);
    s.faults().send_malformed();
    let deadline = Instant::now() + T;
    let e = loop {
        assert!(Instant::now() < deadline, "no malformed packet");
        match c.recv(T) {
            Ok(_) => {}
            Err(e) => break e,
        }
    };
    match &e {
        RtdeError::Malformed { detail, .. } => {
            assert!(matches!(**detail, RtdeError::DataSize { .. }), "{detail}")
        }
        e => panic!("{e}"),
    }
    // Framing was intact: the stream goes on.
    next_data(&mut c);

    // Malformed reply to a request.
    let mut c2 = connect(&s);
    s.faults().send_malformed();
    let e = c2.setup_outputs(&["timestamp"], 10.0).unwrap_err();
    assert!(matches!(e, RtdeError::Malformed { .. }), "{e}");
}

#[test]
fn server_survives_malformed_clients() {
    let (s, toy) = server();
    let mut rng = fram::util::SplitMix64::new(7);
    let mut garbage: Vec<Vec<u8>> = vec![
        vec![0, 2, b'V'],                   // size below the header
        vec![0, 3, b'R'],                   // unknown type
        vec![0, 4, b'V', 2],                // protocol request cut short
        vec![0, 7, b'O', 0x7f, 0xf8, 0, 0], // frequency cut short
        vec![0, 8, b'U', 9, 0, 0, 0, 0],    // data for an unknown recipe
        vec![0, 6, b'M', 9, 0, 0],          // text length past the payload
    ];
    let mut nan = vec![0, 12, b'O', 0x7f, 0xf8, 0, 0, 0, 0, 0, 0, b'a'];
    garbage.push(std::mem::take(&mut nan));
    for _ in 0..20 {
        let n = (rng.next_u64() % 200) as usize + 3;
        garbage.push((0..n).map(|_| rng.next_u64() as u8).collect());
    }
    for g in &garbage {
        let mut t = raw(&s);
        // A valid request first, then the garbage.
        t.write_all(&encode(&Packet::RequestProtocolVersion(2)).unwrap())
            .unwrap();
        assert_eq!(raw_reply(&mut t), Packet::ProtocolVersionReply(true));
        let _ = t.write_all(g);
        // The server closes the connection (or waits for more bytes of a huge packet).
        t.set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
        let mut sink = [0u8; 1024];
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(500) {
            match t.read(&mut sink) {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
        }
    }
    assert!(
        s.events()
            .iter()
            .filter(|e| e.contains("malformed packet"))
            .count()
            >= 7,
        "{:#?}",
        s.events()
    );
    // Inputs on a started session of a client that then sends garbage: applied up to it.
    let mut c = connect(&s);
    let r = c.setup_inputs(&["input_int_register_30"]).unwrap();
    c.start().unwrap();
    c.send_inputs(&r, &[Value::I32(5)]).unwrap();
    assert!(eventually(T, || toy.get("input_int_register_30")
        == Some(Value::I32(5))));
    // Still serving.
    let mut ok = streaming(&s);
    next_data(&mut ok);
    s.shutdown();
}

#[test]
fn server_takes_extreme_frequencies_and_refuses_long_name_lists() {
    let (s, _) = server();
    let mut t = raw(&s);
    t.write_all(&encode(&Packet::RequestProtocolVersion(2)).unwrap())
        .unwrap();
    assert_eq!(raw_reply(&mut t), Packet::ProtocolVersionReply(true));
    // Tiny, subnormal, zero, huge: served (capped or clamped), never a panic.
    for f in [1e-300, 5e-324, 0.0, 1e9, f64::MAX] {
        t.write_all(
            &encode(&Packet::SetupOutputs {
                frequency: f,
                names: vec!["timestamp".into()],
            })
            .unwrap(),
        )
        .unwrap();
        match raw_reply(&mut t) {
            Packet::SetupOutputsReply { recipe_id, types } => {
                assert!(recipe_id >= 1, "{f}");
                assert_eq!(types, [VarType::Double]);
            }
            other => panic!("{other:?}"),
        }
    }
    // A names list over the controller's 2048 bytes: malformed, the client is closed.
    let long = "a".repeat(2049);
    let mut p = vec![0, 0, b'I'];
    p.extend_from_slice(long.as_bytes());
    let n = (p.len() as u16).to_be_bytes();
    p[..2].copy_from_slice(&n);
    t.write_all(&p).unwrap();
    assert!(matches!(
        raw_reply(&mut t),
        Packet::Text {
            level: TextLevel::Error,
            ..
        }
    ));
    assert!(eventually(T, || s
        .events()
        .iter()
        .any(|e| e.contains("malformed") && e.contains("2048"))));

    // recv with a zero timeout and nothing there: a timeout, at once.
    let mut c = connect(&s);
    let t0 = Instant::now();
    assert!(matches!(
        c.recv(Duration::ZERO),
        Err(RtdeError::Timeout { .. })
    ));
    assert!(t0.elapsed() < Duration::from_millis(500));
}

#[test]
fn shutdown_closes_clients() {
    let (s, _) = server();
    let mut c = streaming(&s);
    let t0 = Instant::now();
    s.shutdown();
    assert!(t0.elapsed() < Duration::from_secs(2));
    let e = loop {
        match c.recv(Duration::from_millis(500)) {
            Ok(_) => {}
            Err(e) => break e,
        }
    };
    assert!(matches!(e, RtdeError::Closed { .. }), "{e}");
}

/// A scripted controller that sends what a real one may send around its replies: text messages
/// before and between them, a repeated reply nobody asked for, types with a trailing comma, and
/// recipe ids that do not start at 1.
#[test]
fn client_tolerates_what_a_controller_sends() {
    fn packet(ty: u8, body: &[u8]) -> Vec<u8> {
        let mut p = ((body.len() + 3) as u16).to_be_bytes().to_vec();
        p.push(ty);
        p.extend_from_slice(body);
        p
    }
    fn text(msg: &str) -> Vec<u8> {
        let mut b = vec![msg.len() as u8];
        b.extend_from_slice(msg.as_bytes());
        b.push(4);
        b.extend_from_slice(b"PLC ");
        b.push(3); // INFO
        packet(b'M', &b)
    }
    fn read_request(t: &mut TcpStream) -> u8 {
        let mut h = [0u8; 3];
        t.read_exact(&mut h).unwrap();
        let n = u16::from_be_bytes([h[0], h[1]]) as usize;
        let mut rest = vec![0u8; n - 3];
        t.read_exact(&mut rest).unwrap();
        h[2]
    }
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let h = thread::spawn(move || {
        let (mut t, _) = l.accept().unwrap();
        t.set_read_timeout(Some(T)).unwrap();
        assert_eq!(read_request(&mut t), b'V');
        t.write_all(&text("booting")).unwrap();
        t.write_all(&packet(b'P', &[1])).unwrap(); // a pause reply nobody asked for
        t.write_all(&packet(b'V', &[1])).unwrap();
        assert_eq!(read_request(&mut t), b'v');
        let mut v = Vec::new();
        for x in [5u32, 12, 0, 1234] {
            v.extend_from_slice(&x.to_be_bytes());
        }
        t.write_all(&text("hello")).unwrap();
        t.write_all(&packet(b'v', &v)).unwrap();
        assert_eq!(read_request(&mut t), b'O');
        let mut o = vec![7u8];
        o.extend_from_slice(b"DOUBLE,INT32,");
        t.write_all(&packet(b'O', &o)).unwrap();
        assert_eq!(read_request(&mut t), b'S');
        t.write_all(&packet(b'S', &[1])).unwrap();
        t.write_all(&packet(b'S', &[1])).unwrap(); // repeated
        for i in 0..3u8 {
            let mut d = vec![7u8];
            d.extend_from_slice(&(f64::from(i) * 0.002).to_be_bytes());
            d.extend_from_slice(&7i32.to_be_bytes());
            t.write_all(&packet(b'U', &d)).unwrap();
            t.write_all(&text("tick")).unwrap();
        }
        let mut rest = [0u8; 64];
        let _ = t.read(&mut rest);
    });
    let mut c = RtdeClient::connect(addr, T).expect("negotiates past text and a stray reply");
    assert_eq!(c.controller_version().to_string(), "5.12.0.1234");
    c.setup_outputs(&["timestamp", "robot_mode"], 500.0)
        .expect("types with a trailing comma");
    assert_eq!(c.output_recipes()[0].id, 7);
    c.start().expect("start");
    let (mut data, mut texts) = (Vec::new(), 0);
    while data.len() < 3 {
        match c.recv(T).expect("stream") {
            Received::Data { recipe_id, values } => {
                assert_eq!(recipe_id, 7);
                data.push(values);
            }
            Received::Text { .. } => texts += 1,
        }
    }
    assert_eq!(data[2], vec![Value::F64(0.004), Value::I32(7)]);
    assert!(texts >= 2, "{texts}");
    assert_eq!(c.unsolicited_replies(), 2);
    drop(c);
    h.join().unwrap();
}
