//! The UR controller simulator: one simulated UR e-Series controller per arm, on loopback —
//! the RTDE server ([`rtde_server`](super::rtde_server)) over the kinematic arm
//! ([`arm_sim`](super::arm_sim)) stepped at the control period in real time, with the full RTDE
//! variable table and the clients' IO ([`sim_io`](super::sim_io)), a secondary-interface
//! receiver that loads the servo program it is sent, the Dashboard Server
//! ([`dashboard`](super::dashboard)) and the Robotiq socket ([`robotiq`](super::robotiq)). Faults for tests: dropped connection, stalled stream, malformed
//! packets (RTDE), protective stop (arm).
use std::io::Read;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::robot::arm_sim::{ArmSim, ArmSimConfig};
use crate::robot::dashboard::{self, DashboardServer};
use crate::robot::robotiq::{RobotiqSim, RobotiqSimHandle};
use crate::robot::rtde::Value;
use crate::robot::rtde_server::{Faults, RtdeBackend, RtdeServer, ServerHandle};
use crate::robot::session::Endpoints;
use crate::robot::sim_io::{output_value, register, IoState};

/// Why the UR controller simulator (`fram-deploy --robot sim`, `sim-controller`) cannot start.
#[derive(Debug, thiserror::Error)]
pub enum ControllerSimError {
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Start(String),
}

/// Where and how the simulated controller runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimControllerConfig {
    pub bind: IpAddr,
    /// 0 picks a free port.
    pub rtde_port: u16,
    pub script_port: u16,
    pub gripper_port: u16,
    /// Dashboard Server port (29999 on a controller).
    pub dashboard_port: u16,
    pub initial_q: [f64; 6],
    pub arm: ArmSimConfig,
    /// Largest RTDE output frequency (Hz): 500 on e-Series, 125 on CB3.
    pub max_frequency: f64,
}

impl Default for SimControllerConfig {
    fn default() -> Self {
        Self {
            bind: IpAddr::V4(Ipv4Addr::LOCALHOST),
            rtde_port: 30004,
            script_port: 30002,
            gripper_port: 63352,
            dashboard_port: 29999,
            // Tool pointing down in front of the base, elbow up.
            initial_q: [0.0, -1.6, 1.7, -1.7, -std::f64::consts::FRAC_PI_2, 0.0],
            arm: ArmSimConfig::default(),
            max_frequency: 500.0,
        }
    }
}

struct Backend {
    arm: Arc<Mutex<ArmSim>>,
    io: Arc<Mutex<IoState>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl RtdeBackend for Backend {
    fn output(&self, name: &str) -> Option<Value> {
        let io = lock(&self.io).clone();
        output_value(name, &lock(&self.arm), &io)
    }

    fn input(&self, name: &str, value: Value) {
        if lock(&self.io).write(name, &value) {
            return;
        }
        let mut a = lock(&self.arm);
        match value {
            Value::F64(x) => {
                if let Some(n) = register(name, "input_double_register_") {
                    let _ = a.set_input_double(n, x);
                }
            }
            Value::I32(x) => {
                if let Some(n) = register(name, "input_int_register_") {
                    let _ = a.set_input_int(n, x);
                }
            }
            _ => {}
        }
    }

    fn controller_version(&self) -> (u32, u32, u32, u32) {
        dashboard::VERSION
    }
}

/// A running simulated controller.
pub struct SimController {
    arm: Arc<Mutex<ArmSim>>,
    io: Arc<Mutex<IoState>>,
    rtde: ServerHandle,
    dashboard: DashboardServer,
    gripper: RobotiqSimHandle,
    script_addr: SocketAddr,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    scripts: Arc<Mutex<Vec<String>>>,
}

impl SimController {
    pub fn spawn(cfg: &SimControllerConfig) -> Result<Self, ControllerSimError> {
        let arm = ArmSim::new(cfg.initial_q, cfg.arm)
            .map_err(|e| ControllerSimError::Start(e.to_string()))?;
        let arm = Arc::new(Mutex::new(arm));
        let stop = Arc::new(AtomicBool::new(false));
        let io = Arc::new(Mutex::new(IoState::default()));
        let rtde = RtdeServer::spawn(
            SocketAddr::new(cfg.bind, cfg.rtde_port),
            Arc::new(Backend {
                arm: arm.clone(),
                io: io.clone(),
            }),
            cfg.max_frequency,
        )
        .map_err(|e| ControllerSimError::Start(format!("RTDE server: {e}")))?;
        let dashboard =
            DashboardServer::spawn(SocketAddr::new(cfg.bind, cfg.dashboard_port), arm.clone())
                .map_err(|source| ControllerSimError::Io {
                    what: format!(
                        "binding the Dashboard Server on {}:{}",
                        cfg.bind, cfg.dashboard_port
                    ),
                    source,
                })?;
        let gripper = RobotiqSim::spawn(SocketAddr::new(cfg.bind, cfg.gripper_port))
            .map_err(|e| ControllerSimError::Start(format!("Robotiq socket: {e}")))?;
        let script =
            TcpListener::bind(SocketAddr::new(cfg.bind, cfg.script_port)).map_err(|source| {
                ControllerSimError::Io {
                    what: format!(
                        "binding the secondary interface on {}:{}",
                        cfg.bind, cfg.script_port
                    ),
                    source,
                }
            })?;
        let script_addr = script
            .local_addr()
            .map_err(|source| ControllerSimError::Io {
                what: "secondary interface address".into(),
                source,
            })?;
        script
            .set_nonblocking(true)
            .map_err(|source| ControllerSimError::Io {
                what: "secondary interface".into(),
                source,
            })?;
        let scripts = Arc::new(Mutex::new(Vec::new()));
        let mut threads = Vec::new();
        // The control loop: one step per period, on a steady clock.
        {
            let (arm, stop) = (arm.clone(), stop.clone());
            let period = Duration::from_secs_f64(cfg.arm.period);
            threads.push(std::thread::spawn(move || {
                // Like the controller's real-time loop (best effort on a shared machine).
                let _ = crate::robot::priority::make_realtime(
                    crate::robot::priority::SERVO_RT_PRIORITY,
                );
                let mut next = Instant::now();
                while !stop.load(Ordering::SeqCst) {
                    lock(&arm).step();
                    next += period;
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    } else {
                        // Late (machine busy): simulated time falls behind instead of bursting
                        // through steps with no inputs in between.
                        next = now;
                    }
                }
            }));
        }
        // The secondary interface: a program is everything a client sends before closing.
        {
            let (arm, stop, scripts) = (arm.clone(), stop.clone(), scripts.clone());
            threads.push(std::thread::spawn(move || {
                while !stop.load(Ordering::SeqCst) {
                    match script.accept() {
                        Ok((s, _)) => {
                            let _ = s.set_nonblocking(false);
                            let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
                            let mut text = String::new();
                            let ok = s.take(1 << 20).read_to_string(&mut text).is_ok();
                            let outcome = if ok {
                                lock(&arm).load_script(&text).map_err(|e| e.to_string())
                            } else {
                                Err("unreadable program".into())
                            };
                            if let Ok(mut l) = scripts.lock() {
                                l.push(match outcome {
                                    Ok(()) => "loaded".to_string(),
                                    Err(e) => format!("rejected: {e}"),
                                });
                            }
                        }
                        Err(_) => std::thread::sleep(Duration::from_millis(10)),
                    }
                }
            }));
        }
        Ok(Self {
            arm,
            io,
            rtde,
            dashboard,
            gripper,
            script_addr,
            stop,
            threads,
            scripts,
        })
    }

    pub fn endpoints(&self) -> Endpoints {
        Endpoints {
            rtde: self.rtde.local_addr(),
            script: self.script_addr,
            gripper: self.gripper.local_addr(),
        }
    }

    /// The Dashboard Server's address.
    pub fn dashboard_addr(&self) -> SocketAddr {
        self.dashboard.local_addr()
    }

    /// The IO clients have written (digital/analog outputs, speed slider, bit registers).
    pub fn io(&self) -> IoState {
        lock(&self.io).clone()
    }

    /// RTDE faults: dropped connections, stalled stream, malformed packets.
    pub fn rtde_faults(&self) -> &Faults {
        self.rtde.faults()
    }

    /// Trip a protective stop.
    pub fn protective_stop(&self) {
        lock(&self.arm).protective_stop();
    }

    /// Run `f` on the simulated arm (inspection in tests).
    pub fn with_arm<R>(&self, f: impl FnOnce(&ArmSim) -> R) -> R {
        f(&lock(&self.arm))
    }

    /// Finger position of the simulated gripper (0 open … 255 closed).
    pub fn gripper_position(&self) -> u8 {
        self.gripper.position()
    }

    /// What happened to each program sent to the secondary interface.
    pub fn scripts(&self) -> Vec<String> {
        self.scripts.lock().map(|l| l.clone()).unwrap_or_default()
    }

    pub fn shutdown(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        self.rtde.shutdown();
        self.dashboard.shutdown();
        self.gripper.shutdown();
    }
}
