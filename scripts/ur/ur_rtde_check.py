"""Drive fram's UR controller simulator with ur_rtde (SDU Robotics, PyPI), as a user would.

Each mode prints one JSON object per line on stdout; tests/ur_rtde.rs runs it with the
.venv-ur of scripts/setup-ur-rtde.sh and checks the figures.

  python ur_rtde_check.py receive HOST     # default recipe: rate, getters, FK of actual_q
  python ur_rtde_check.py io HOST          # RTDEIOInterface writes, read back by a receiver
  python ur_rtde_check.py protective HOST  # prints {"ready"...}; on a stdin line, polls isProtectiveStopped
  python ur_rtde_check.py dashboard HOST   # DashboardClient commands
"""
import json
import math
import sys
import time

import rtde_receive


def out(**kw):
    print(json.dumps(kw), flush=True)


# UR5e nominal DH parameters (Universal Robots' published table), independent of fram's.
D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]


def matmul(x, y):
    return [[sum(x[i][k] * y[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


def fk(q):
    t = [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)]
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(ALPHA[i]), math.sin(ALPHA[i])
        t = matmul(t, [[ct, -st * ca, st * sa, A[i] * ct],
                       [st, ct * ca, -ct * sa, A[i] * st],
                       [0.0, sa, ca, D[i]],
                       [0.0, 0.0, 0.0, 1.0]])
    return t


def rotvec(r):
    """Rotation matrix -> axis-angle vector (UR's rx, ry, rz), angle in [0, pi]."""
    c = max(-1.0, min(1.0, (r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0))
    ang = math.acos(c)
    if ang < 1e-12:
        return [0.0, 0.0, 0.0]
    if math.pi - ang < 1e-6:
        # Near pi: from the diagonal.
        axis = [math.sqrt(max(0.0, (r[i][i] + 1.0) / 2.0)) for i in range(3)]
        if r[0][1] < 0:
            axis[1] = -axis[1]
        if r[0][2] < 0:
            axis[2] = -axis[2]
        return [ang * a for a in axis]
    s = 2.0 * math.sin(ang)
    axis = [(r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
    return [ang * a for a in axis]


def pose_error(pose, q):
    t = fk(q)
    pos = max(abs(pose[i] - t[i][3]) for i in range(3))
    # Compare rotations, not vectors (rx, ry, rz and its 2pi-equivalents name one rotation).
    rv = pose[3:]
    ang = math.sqrt(sum(v * v for v in rv))
    if ang < 1e-12:
        r = [[1.0 if i == j else 0.0 for j in range(3)] for i in range(3)]
    else:
        k = [v / ang for v in rv]
        c, s, v = math.cos(ang), math.sin(ang), 1.0 - math.cos(ang)
        r = [[c + k[0] * k[0] * v, k[0] * k[1] * v - k[2] * s, k[0] * k[2] * v + k[1] * s],
             [k[1] * k[0] * v + k[2] * s, c + k[1] * k[1] * v, k[1] * k[2] * v - k[0] * s],
             [k[2] * k[0] * v - k[1] * s, k[2] * k[1] * v + k[0] * s, c + k[2] * k[2] * v]]
    rot = max(abs(r[i][j] - t[i][j]) for i in range(3) for j in range(3))
    return pos, rot


def receive(host):
    r = rtde_receive.RTDEReceiveInterface(host)
    # Rate: distinct controller timestamps seen while polling for 2 s of wall time.
    seen, t0 = set(), time.time()
    while time.time() - t0 < 2.0:
        seen.add(r.getTimestamp())
    wall = time.time() - t0
    ts = sorted(seen)
    q, pose = r.getActualQ(), r.getActualTCPPose()
    pos, rot = pose_error(pose, q)
    out(mode="receive", rate_hz=len(seen) / wall, span_s=ts[-1] - ts[0], n=len(seen),
        q=q, pose=pose, fk_pos_err=pos, fk_rot_err=rot,
        robot_mode=r.getRobotMode(), safety_mode=r.getSafetyMode(),
        robot_status=r.getRobotStatus(), safety_bits=r.getSafetyStatusBits(),
        runtime_state=r.getRuntimeState(), joint_mode=list(r.getJointMode()),
        temperatures=r.getJointTemperatures(), accelerometer=r.getActualToolAccelerometer(),
        main_voltage=r.getActualMainVoltage(), speed_scaling=r.getSpeedScaling(),
        tcp_speed=r.getActualTCPSpeed(), target_q=r.getTargetQ(), target_qdd=r.getTargetQdd(),
        payload=r.getPayload(), payload_inertia=r.getPayloadInertia(),
        output_int_12=r.getOutputIntRegister(12), output_double_12=r.getOutputDoubleRegister(12),
        protective=r.isProtectiveStopped(), emergency=r.isEmergencyStopped())
    r.disconnect()


def io(host):
    import rtde_io
    rec = rtde_receive.RTDEReceiveInterface(host)
    w = rtde_io.RTDEIOInterface(host)
    ok = [w.setStandardDigitalOut(3, True), w.setToolDigitalOut(1, True),
          w.setConfigurableDigitalOut(2, True), w.setSpeedSlider(0.4),
          w.setAnalogOutputVoltage(1, 0.25), w.setInputIntRegister(18, 42),
          w.setInputDoubleRegister(20, 2.5)]
    deadline, bits = time.time() + 2.0, 0
    while time.time() < deadline:
        bits = rec.getActualDigitalOutputBits()
        if bits & (1 << 3) and rec.getSpeedScaling() < 0.5:
            break
        time.sleep(0.01)
    out(mode="io", ok=ok, digital_out=bits, speed_scaling=rec.getSpeedScaling(),
        analog_out1=rec.getStandardAnalogOutput1(), dout3=rec.getDigitalOutState(3))
    w.disconnect()
    rec.disconnect()


def protective(host):
    r = rtde_receive.RTDEReceiveInterface(host)
    out(mode="protective", ready=True, protective=r.isProtectiveStopped())
    sys.stdin.readline()
    deadline, stopped = time.time() + 2.0, False
    while time.time() < deadline and not stopped:
        stopped = r.isProtectiveStopped()
        time.sleep(0.005)
    out(mode="protective", ready=False, protective=stopped, safety_bits=r.getSafetyStatusBits(),
        safety_mode=r.getSafetyMode())
    r.disconnect()


def dashboard(host):
    import dashboard_client
    d = dashboard_client.DashboardClient(host)
    d.connect()
    res = {"connected": d.isConnected(), "remote": d.isInRemoteControl(),
           "mode_before": d.robotmode(), "version": d.polyscopeVersion(),
           "model": d.getRobotModel()}
    d.powerOff()
    res["mode_off"] = d.robotmode()
    d.powerOn()
    res["mode_on"] = d.robotmode()
    d.brakeRelease()
    res["mode_released"] = d.robotmode()
    res["safety"] = d.safetystatus()
    res["running"] = d.running()
    d.disconnect()
    out(mode="dashboard", **res)


if __name__ == "__main__":
    {"receive": receive, "io": io, "protective": protective, "dashboard": dashboard}[sys.argv[1]](sys.argv[2])
