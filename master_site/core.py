"""The master site's pure core: trajectory, HJI-RBF controller and simulated arm, tick by tick.

A tick k (t_k = k·dt) is: `outgoing()` — the state at t_k as a message; `receive()` — the
slave samples delivered by t_k; `step()` — control law on the state at t_k, torque held, RK4
to t_(k+1). The in-process engine and the Zenoh site both drive exactly these calls in this
order, which is what makes a lockstep run bit-identical to an in-process one.
"""

from __future__ import annotations

import math
from typing import Any

from common.config import Config
from common.coupling import TherapistAdmittance, WavePort, master_port
from common.hji_rbf import HjiRbfController
from common.plant import Arm, State
from common.protocol import Inbox, MasterState, SlaveState, encode
from common.tdpa import TdpaPort
from common.traces import TraceBuffer
from common.trajectory import Trajectory, start_state

MASTER_COLUMNS = (
    "t_s",
    "q1_rad", "q2_rad", "dq1_radps", "dq2_radps",
    "qd1_rad", "qd2_rad", "dqd1_radps", "dqd2_radps",
    "tau1_Nm", "tau2_Nm", "u1_Nm", "u2_Nm", "What_sigma1_Nm", "What_sigma2_Nm", "W_norm",
    "Delta1_Nm", "Delta2_Nm", "d1_Nm", "d2_Nm",
    "x_m", "y_m", "dx_mps", "dy_mps", "ddx_mps2", "ddy_mps2",
    "fb_fe_x_N", "fb_fe_y_N", "fb_age_ms", "fb_seq",
    "fr_x_N", "fr_y_N", "qa1_rad", "qa2_rad",
    "pc_alpha_Nspm", "pc_dissipated_J",
)  # fmt: skip


# events kept in a report (the rest are counted) [events]
MAX_REPORTED_EVENTS = 200


class MasterCore:
    """Master site state and the three calls of a tick (a `SiteCore` for the site runner)."""

    role = "master"
    peer = "slave"

    def __init__(self, cfg: Config, trajectory: Trajectory, boot_ns: int = 0) -> None:
        self.cfg = cfg
        self.arm = Arm.from_config(cfg.arm, cfg.disturbance)
        self.controller = HjiRbfController(cfg.master, self.arm)
        self.trajectory = trajectory
        self.dt = cfg.run.dt_s
        self.boot_ns = boot_ns
        self.k = 0
        self.state: State = start_state(cfg, trajectory)
        # feedback older than the slave's limit on its own samples is dropped (too_old) as
        # there: a force seconds old is not reflected, and the feedback counts as lost
        self.inbox = Inbox(SlaveState, max_age_ns=int(cfg.safety.max_sample_age_s * 1e9))
        # slave feedback watch: lost after the slave's watchdog time without a fresh sample
        self._feedback_timeout_s = cfg.safety.watchdog_s
        self._fresh_k = 0
        self.feedback_lost = False
        self.feedback_lost_ticks = 0
        self.feedback_events: list[dict[str, object]] = []
        self.trace = TraceBuffer(MASTER_COLUMNS)
        self.sent = 0
        self._desired_acc = cfg.master.xddot_source == "desired"
        self._prev_dx: tuple[float, float] | None = None
        self._qd = trajectory.sample(0.0)
        self._ee = self._end_effector()
        # bilateral: the therapist yields to the reflected force f_r (SPEC §6)
        bil = cfg.bilateral
        self.mode = bil.mode
        self.admittance = TherapistAdmittance(bil, self.dt) if bil.mode != "off" else None
        self._reflect_gain = bil.reflect_gain
        self._b = bil.wave_impedance_Ns_per_m
        self.wave = WavePort(bil, self.dt)
        # tdpa: the master port's energy books and passivity controller
        self.tdpa = TdpaPort() if bil.mode == "tdpa" else None

    @property
    def t(self) -> float:
        """Simulation time of the current tick [s]."""
        return self.k * self.dt

    def _end_effector(self) -> tuple[float, float, float, float, float, float]:
        """x_M, ẋ_M and ẍ_M at the current tick; ẍ never from the sampled q̈ (SPEC §4)."""
        q1, q2, w1, w2 = self.state
        if self._desired_acc:
            return self.arm.ee_kinematics(q1, q2, w1, w2, self._qd[4], self._qd[5])
        x, y, dx, dy, _, _ = self.arm.ee_kinematics(q1, q2, w1, w2, 0.0, 0.0)
        if self._prev_dx is None:
            ddx = ddy = 0.0
        else:
            ddx = (dx - self._prev_dx[0]) / self.dt
            ddy = (dy - self._prev_dx[1]) / self.dt
        return x, y, dx, dy, ddx, ddy

    def outgoing(self, send_ns: int) -> bytes:
        """The state at t_k as a payload."""
        return encode(self.state_record(send_ns))

    def state_record(self, send_ns: int) -> MasterState:
        """The state at t_k as a record (what `outgoing` encodes)."""
        q1, q2, w1, w2 = self.state
        x, y, dx, dy, ddx, ddy = self._ee
        qa = self.admittance.q if self.admittance is not None else (0.0, 0.0)
        self.sent += 1
        return MasterState(
            self.k, self.boot_ns, self.t, send_ns,
            (q1, q2), (w1, w2), (self._qd[0] + qa[0], self._qd[1] + qa[1]),
            (x, y), (dx, dy), (ddx, ddy),
            self.wave.out, self.wave.sent_energy_J,
            None if self.tdpa is None else self.tdpa.in_J,
        )  # fmt: skip

    def receive(self, payload: bytes, now_ns: int, attachment: bytes | None = None) -> None:
        """Offer one delivered slave payload to the inbox."""
        if self.inbox.offer(payload, now_ns, attachment):
            self._fresh_k = self.k

    def receive_record(self, msg: Any, now_ns: int) -> None:
        """Offer one delivered record: checked on a receiving thread (`Inbox.check`: the
        record or why it is dropped), or one that never crossed a wire (the in-process
        engine)."""
        if self.inbox.offer_record(msg, now_ns):
            self._fresh_k = self.k

    def status(self) -> dict[str, object]:
        """The master's status fields: whether the slave's feedback arrives."""
        return {"feedback": "lost" if self.feedback_lost else "ok"}

    def report(self) -> dict[str, object]:
        """The master's section of the site report."""
        return {"feedback": self.feedback_report()}

    def feedback_report(self) -> dict[str, object]:
        """Ticks without feedback and when it was lost and back."""
        return {
            "lost_ticks": self.feedback_lost_ticks,
            "events": self.feedback_events[:MAX_REPORTED_EVENTS],
        }

    def finish(self, stop_requested: bool) -> None:
        """Nothing to wind down: the therapist's arm is simulated and drives no one."""

    @property
    def winding_down(self) -> bool:
        return False

    def events_since(self, cursor: int) -> tuple[list[tuple[float, str, str]], int]:
        """Feedback lost / back since `cursor`, as (t_s, text, level)."""
        new = self.feedback_events[cursor:]
        events = [
            (float(e["t_s"]), f"feedback from the slave {e['feedback']}",  # type: ignore[arg-type]
             "WARN" if e["feedback"] == "lost" else "INFO")
            for e in new
        ]  # fmt: skip
        return events, cursor + len(new)

    def _watch_feedback(self, t: float) -> None:
        """The master keeps running without feedback, but says so (events, status)."""
        lost = (self.k - self._fresh_k) * self.dt > self._feedback_timeout_s
        if lost != self.feedback_lost:
            self.feedback_lost = lost
            self.feedback_events.append({"t_s": t, "feedback": "lost" if lost else "back"})
        if lost:
            self.feedback_lost_ticks += 1

    def _reflected_force(self, fb: SlaveState | None, dx: float, dy: float) -> tuple[float, float]:
        """f_r, the force the channel applies on the therapist [N]; in wave mode also the
        next forward wave u_M (sent with the next state), from the same v_M."""
        if self.mode == "direct":
            if fb is None:
                return 0.0, 0.0
            g = self._reflect_gain
            return g * fb.f_e_N[0], g * fb.f_e_N[1]
        if self.tdpa is not None:
            # direct, through the master port's passivity controller
            g = self._reflect_gain
            if fb is None:
                return self.tdpa.master((0.0, 0.0), (dx, dy), None, self.dt)
            f_raw = (g * fb.f_e_N[0], g * fb.f_e_N[1])
            return self.tdpa.master(f_raw, (dx, dy), fb.tdpa_energy_J, self.dt)
        v = (
            self.wave.incoming(None, None)
            if fb is None
            else self.wave.incoming(fb.wave, fb.wave_energy_J)
        )
        (Fx, Fy), u = master_port(self._b, (dx, dy), v)
        self.wave.send(u)
        return -Fx, -Fy

    def _commanded(
        self, fb: SlaveState | None, q1: float, q2: float, dx: float, dy: float
    ) -> tuple[tuple[float, float, float, float, float, float], float, float]:
        """q_d' = q_d + q_a: the training trajectory after the therapist yielded to f_r."""
        adm = self.admittance
        qd = self._qd
        if adm is None:
            return qd, 0.0, 0.0
        fx, fy = self._reflected_force(fb, dx, dy)
        tau1, tau2 = self.arm.jacobian_transpose_force(q1, q2, fx, fy)
        a1, a2 = adm.accel(0, tau1), adm.accel(1, tau2)
        cmd = (
            qd[0] + adm.q[0], qd[1] + adm.q[1], qd[2] + adm.dq[0], qd[3] + adm.dq[1],
            qd[4] + a1, qd[5] + a2,
        )  # fmt: skip
        adm.step(tau1, tau2)
        return cmd, fx, fy

    def step(self) -> None:
        """Control law at t_k, one RK4 step to t_(k+1), one trace row."""
        q = self.state
        q1, q2, w1, w2 = q
        dt = self.dt
        t = self.k * dt
        arm = self.arm
        x, y, dx, dy, ddx, ddy = self._ee
        fb = self.inbox.latest
        qa1, qa2 = self.admittance.q if self.admittance is not None else (0.0, 0.0)
        qd, fr_x, fr_y = self._commanded(fb, q1, q2, dx, dy)
        pc = self.tdpa
        pc_alpha, pc_J = (0.0, 0.0) if pc is None else (pc.last_gain, pc.dissipated_J)
        tau1, tau2, u1, u2, ws1, ws2, W_norm = self.controller.update(q, qd, dt)
        Delta1, Delta2, d1, d2 = arm.uncertainty(q1, q2, w1, w2)
        self._watch_feedback(t)
        if fb is None:
            fe_x = fe_y = age_ms = math.nan
            fb_seq = -1.0
        else:
            fe_x, fe_y = fb.f_e_N
            age_ms = (t - fb.t_sim_s) * 1e3
            fb_seq = float(fb.seq)
        self.trace.append(
            (
                t, q1, q2, w1, w2, qd[0], qd[1], qd[2], qd[3],
                tau1, tau2, u1, u2, ws1, ws2, W_norm, Delta1, Delta2, d1, d2,
                x, y, dx, dy, ddx, ddy, fe_x, fe_y, age_ms, fb_seq, fr_x, fr_y, qa1, qa2,
                pc_alpha, pc_J,
            )
        )  # fmt: skip
        self.state = arm.step(q, tau1, tau2, dt)
        self.k += 1
        self._prev_dx = (dx, dy)
        self._qd = self.trajectory.sample(self.k * dt)
        self._ee = self._end_effector()
