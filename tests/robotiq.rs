//! The Robotiq URCap client against the simulated server (and a few scripted fake servers), on
//! loopback with OS-assigned ports. Every test is bounded by timeouts well under 5 s.
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use fram::robot::{
    closed_from_action, Gripper, GripperError, GripperStatus, ObjectStatus, RobotiqSim,
};

const TIMEOUT: Duration = Duration::from_secs(1);

fn loopback() -> SocketAddr {
    "127.0.0.1:0".parse().expect("loopback address")
}

fn sim() -> fram::robot::RobotiqSimHandle {
    RobotiqSim::spawn(loopback()).expect("simulator starts")
}

#[test]
fn activate_close_open() {
    let t0 = Instant::now();
    let sim = sim();
    let mut g = Gripper::connect(sim.local_addr(), TIMEOUT).expect("connect");
    assert_eq!(g.status().unwrap(), GripperStatus::Reset);
    g.activate(TIMEOUT).expect("activation");
    assert_eq!(g.status().unwrap(), GripperStatus::Active);
    assert_eq!(g.get("GTO").unwrap(), 1);
    assert_eq!(g.fault().unwrap(), 0);
    g.set_speed_force(255, 100).unwrap();
    assert_eq!(g.get("SPE").unwrap(), 255);
    assert_eq!(g.get("FOR").unwrap(), 100);

    // Close: the action's sign says so.
    g.command(closed_from_action(0.9)).unwrap();
    assert_eq!(g.requested().unwrap(), 255);
    assert_eq!(sim.requested(), 255);
    assert_eq!(g.object().unwrap(), ObjectStatus::Moving);
    let start = Instant::now();
    let how = g.wait_until_stopped(Duration::from_secs(2)).unwrap();
    let took = start.elapsed();
    assert_eq!(how, ObjectStatus::AtPosition);
    assert!(g.position().unwrap() >= 250);
    assert_eq!(sim.position(), 255);
    // A full stroke at SPE 255 takes about 0.7 s.
    assert!(
        took > Duration::from_millis(500) && took < Duration::from_millis(1500),
        "{took:?}"
    );

    // Open again.
    g.command(closed_from_action(-0.9)).unwrap();
    assert_eq!(
        g.wait_until_stopped(Duration::from_secs(2)).unwrap(),
        ObjectStatus::AtPosition
    );
    assert!(g.position().unwrap() <= 5);
    assert_eq!(sim.position(), 0);

    // Activating an active gripper is quick and harmless.
    g.activate(TIMEOUT).unwrap();
    sim.shutdown();
    assert!(t0.elapsed() < Duration::from_secs(5));
}

#[test]
fn object_stops_closing_fingers() {
    let sim = sim();
    sim.set_object_at(Some(120));
    let mut g = Gripper::connect(sim.local_addr(), TIMEOUT).unwrap();
    g.activate(TIMEOUT).unwrap();
    g.set_speed_force(255, 50).unwrap();
    g.command(true).unwrap();
    assert_eq!(
        g.wait_until_stopped(Duration::from_secs(2)).unwrap(),
        ObjectStatus::DetectedClosing
    );
    assert_eq!(g.position().unwrap(), 120);
    // Opening releases it.
    g.command(false).unwrap();
    assert_eq!(
        g.wait_until_stopped(Duration::from_secs(2)).unwrap(),
        ObjectStatus::AtPosition
    );
}

#[test]
fn several_clients_share_one_gripper() {
    let sim = sim();
    let mut a = Gripper::connect(sim.local_addr(), TIMEOUT).unwrap();
    let mut b = Gripper::connect(sim.local_addr(), TIMEOUT).unwrap();
    a.activate(TIMEOUT).unwrap();
    assert_eq!(b.status().unwrap(), GripperStatus::Active);
    a.set_speed_force(255, 10).unwrap();
    a.command(true).unwrap();
    assert_eq!(b.requested().unwrap(), 255);
    assert_eq!(
        b.wait_until_stopped(Duration::from_secs(2)).unwrap(),
        ObjectStatus::AtPosition
    );
    assert_eq!(a.position().unwrap(), 255);
    assert_eq!(sim.connections(), 2);
}

#[test]
fn dropped_connection_is_a_clear_error() {
    let sim = sim();
    let mut g = Gripper::connect(sim.local_addr(), TIMEOUT).unwrap();
    g.activate(TIMEOUT).unwrap();
    sim.drop_connections();
    let start = Instant::now();
    let e = g.position().unwrap_err();
    assert!(
        start.elapsed() < TIMEOUT,
        "noticed without waiting for the timeout"
    );
    assert!(matches!(e, GripperError::Closed { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("closed") && msg.contains("GET POS"), "{msg}");
    // Later requests fail the same way; a new connection works.
    assert!(g.command(true).is_err());
    let mut g = Gripper::connect(sim.local_addr(), TIMEOUT).unwrap();
    assert_eq!(g.status().unwrap(), GripperStatus::Active);

    // A server that is gone altogether.
    let addr = sim.local_addr();
    sim.shutdown();
    assert!(g.position().is_err());
    assert!(matches!(
        Gripper::connect(addr, TIMEOUT),
        Err(GripperError::Connect { .. })
    ));
}

/// Read one reply line from a raw connection.
fn reply(r: &mut BufReader<TcpStream>) -> String {
    let mut line = String::new();
    r.read_line(&mut line).expect("reply");
    line.trim_end().to_string()
}

#[test]
fn garbage_lines_get_error_replies() {
    let sim = sim();
    let raw = TcpStream::connect(sim.local_addr()).unwrap();
    raw.set_read_timeout(Some(TIMEOUT)).unwrap();
    let mut w = raw.try_clone().unwrap();
    let mut r = BufReader::new(raw);
    for bad in [
        &b"HELLO\n"[..],
        b"\xff\xfe\x00\n",
        b"SET POS\n",
        b"SET POS 300\n",
        b"GET\n",
        b"GET NOPE\n",
        b"SET POS 1 GTO\n",
    ] {
        w.write_all(bad).unwrap();
        let got = reply(&mut r);
        assert!(got.starts_with("ERR "), "{bad:?} -> {got}");
    }
    // Blank lines are ignored; CRLF is accepted; several requests in one write each get a reply.
    w.write_all(b"\n\r\nGET POS\r\nGET STA\nGET PRE\n").unwrap();
    assert_eq!(reply(&mut r), "POS 0");
    assert_eq!(reply(&mut r), "STA 0");
    assert_eq!(reply(&mut r), "PRE 0");
    // An over-long line gets one error, and the connection goes on.
    w.write_all(&vec![b'A'; 5000]).unwrap();
    w.write_all(b"\nGET OBJ\n").unwrap();
    assert_eq!(reply(&mut r), "ERR line too long");
    assert_eq!(reply(&mut r), "OBJ 3");

    // The client reports an error reply with the command and the reply.
    let mut g = Gripper::connect(sim.local_addr(), TIMEOUT).unwrap();
    let e = g.get("XYZ").unwrap_err();
    assert!(matches!(e, GripperError::UnexpectedReply { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("GET XYZ") && msg.contains("ERR"), "{msg}");
    // ... and keeps working.
    assert_eq!(g.position().unwrap(), 0);
}

/// A one-connection fake URCap that answers each request line with `answer(line)` (nothing when
/// it returns `None`).
fn fake_server(answer: fn(&str) -> Option<&'static [u8]>) -> (SocketAddr, JoinHandle<()>) {
    let listener = TcpListener::bind(loopback()).unwrap();
    let addr = listener.local_addr().unwrap();
    let handle = std::thread::spawn(move || {
        let Ok((stream, _)) = listener.accept() else {
            return;
        };
        stream
            .set_read_timeout(Some(Duration::from_secs(3)))
            .unwrap();
        let mut w = stream.try_clone().unwrap();
        let mut r = BufReader::new(stream);
        loop {
            let mut line = String::new();
            match r.read_line(&mut line) {
                Ok(0) | Err(_) => return,
                Ok(_) => {
                    if let Some(bytes) = answer(line.trim()) {
                        if w.write_all(bytes).is_err() {
                            return;
                        }
                    }
                }
            }
        }
    });
    (addr, handle)
}

#[test]
fn silent_server_times_out() {
    let (addr, server) = fake_server(|_| None);
    let timeout = Duration::from_millis(200);
    let mut g = Gripper::connect(addr, timeout).unwrap();
    let start = Instant::now();
    let e = g.position().unwrap_err();
    let took = start.elapsed();
    assert!(matches!(e, GripperError::Timeout { .. }), "{e:?}");
    assert!(e.to_string().contains("GET POS"), "{e}");
    assert!(took >= timeout && took < timeout * 5, "{took:?}");
    drop(g);
    server.join().unwrap();
}

#[test]
fn activation_that_never_completes_times_out() {
    let (addr, server) = fake_server(|line| match line {
        "GET STA" => Some(b"STA 1\n"),
        _ => Some(b"ack\n"),
    });
    let mut g = Gripper::connect(addr, TIMEOUT).unwrap();
    let start = Instant::now();
    let e = g.activate(Duration::from_millis(200)).unwrap_err();
    assert!(
        matches!(e, GripperError::ActivationTimeout { last_sta: 1, .. }),
        "{e:?}"
    );
    assert!(start.elapsed() < Duration::from_secs(1));
    drop(g);
    server.join().unwrap();
}

#[test]
fn unterminated_and_odd_replies() {
    let (addr, server) = fake_server(|line| match line {
        // A bare `ack` and an unterminated GET reply are accepted.
        "SET SPE 10 FOR 20" => Some(b"ack"),
        "GET POS" => Some(b"POS 12"),
        // Emergency stop: the URCap answers `?`.
        "GET OBJ" => Some(b"OBJ ?\n"),
        // Wrong variable, out-of-range value, nonsense.
        "GET PRE" => Some(b"POS 3\n"),
        "GET FLT" => Some(b"FLT 300\n"),
        "GET STA" => Some(b"STA 2\n"),
        _ => Some(b"nak\n"),
    });
    let mut g = Gripper::connect(addr, TIMEOUT).unwrap();
    g.set_speed_force(10, 20).unwrap();
    assert_eq!(g.position().unwrap(), 12);
    assert!(matches!(
        g.object().unwrap_err(),
        GripperError::Unavailable { .. }
    ));
    for (e, command) in [
        (g.requested().unwrap_err(), "GET PRE"),
        (g.fault().unwrap_err(), "GET FLT"),
        (g.status().unwrap_err(), "GET STA"),
        (g.command(true).unwrap_err(), "SET POS 255 GTO 1"),
    ] {
        match &e {
            GripperError::UnexpectedReply { command: c, .. } => assert_eq!(c, command),
            other => panic!("{command}: {other:?}"),
        }
    }
    drop(g);
    server.join().unwrap();
}

#[test]
fn closed_mid_reply_is_reported() {
    let listener = TcpListener::bind(loopback()).unwrap();
    let addr = listener.local_addr().unwrap();
    let server = std::thread::spawn(move || {
        if let Ok((mut s, _)) = listener.accept() {
            let mut buf = [0u8; 64];
            let _ = s.read(&mut buf);
            // Half a reply, then gone.
            let _ = s.write_all(b"PO");
        }
    });
    let mut g = Gripper::connect(addr, TIMEOUT).unwrap();
    let e = g.position().unwrap_err();
    // Either the partial reply is taken as the whole (and refused) or the close is seen first.
    assert!(
        matches!(
            e,
            GripperError::Closed { .. } | GripperError::UnexpectedReply { .. }
        ),
        "{e:?}"
    );
    server.join().unwrap();
}
