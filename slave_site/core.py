"""The slave site's pure core: impedance reference, adaptive impedance law, arm and patient.

Same tick shape as the master (`outgoing`, `receive`, `step`). The slave applies the newest
master sample it holds: with a delayed link it follows x_M(t - T); before the first sample
arrives it holds its start pose (which is the master's start pose, from the shared config).
With the supervisor on, a tick without a fresh sample carries the newest one on smoothly and
the next fresh one is faded back in (slave_site/reference.py), so a late sample neither
freezes the reference nor makes it jump.
"""

from __future__ import annotations

import math
from typing import Any

from common.config import Config
from common.coupling import WavePort, slave_port
from common.plant import Arm
from common.protocol import SAFETY_STATES, Inbox, MasterState, SlaveState, encode
from common.tdpa import TdpaReference
from common.traces import TraceBuffer
from common.trajectory import Trajectory, patient_rest_point, start_state
from slave_site.impedance import AdaptiveImpedance, lyapunov, step_end_effector
from slave_site.joint import JointSlave, joint_nan
from slave_site.patients import make_patient
from slave_site.reference import Glide, Reference, RideThrough
from slave_site.safety import HOLD, STOPPED, Supervisor

# below this Ĥ the glide back starts at zero acceleration instead of (U + f_e) / Ĥ [kg]
MIN_H_HAT_FOR_GLIDE_KG = 0.1

SLAVE_COLUMNS = (
    "t_s",
    "xs_x_m", "xs_y_m", "dxs_x_mps", "dxs_y_mps",
    "xref_x_m", "xref_y_m", "dxref_x_mps", "dxref_y_mps",
    "xM_x_m", "xM_y_m", "dxM_x_mps", "dxM_y_mps",
    "fe_x_N", "fe_y_N", "Hhat_x_kg", "Hhat_y_kg", "U_x_N", "U_y_N",
    "s_x", "s_y", "V",
    "qs1_rad", "qs2_rad",
    "master_seq", "master_age_ms", "safety", "link_gap_ms",
    "xcmd_x_m", "xcmd_y_m", "dxcmd_x_mps", "dxcmd_y_mps",
    "pc_beta_mpsN", "pc_dissipated_J", "pc_offset_x_m", "pc_offset_y_m",
    "qr1_rad", "qr2_rad", "dqr1_radps", "dqr2_radps", "dqs1_radps", "dqs2_radps",
    "taus1_Nm", "taus2_Nm", "Ws_sigma1_Nm",
)  # fmt: skip


class SlaveCore:
    """Slave site state and the three calls of a tick (a `SiteCore` for the site runner)."""

    role = "slave"
    peer = "master"

    def __init__(self, cfg: Config, trajectory: Trajectory, boot_ns: int = 0) -> None:
        self.cfg = cfg
        self.dt = cfg.run.dt_s
        self.boot_ns = boot_ns
        self.arm = Arm.from_config(cfg.arm)
        q1, q2, w1, w2 = start_state(cfg, trajectory)
        x, y, dx, dy, _, _ = self.arm.ee_kinematics(q1, q2, w1, w2, 0.0, 0.0)
        # end-effector state (x, y, ẋ, ẏ); it starts where the master starts
        self.state = (x, y, dx, dy)
        self._hold = (x, y, dx, dy, 0.0, 0.0)
        self.patient = make_patient(cfg.patient, (x, y))
        # where the patient's arm rests [m] (display)
        self.patient_rest = patient_rest_point(cfg, trajectory)
        self.impedance = AdaptiveImpedance(cfg.slave, self.dt)
        self.H_true = cfg.slave.H_true_kg
        self._gamma_H = cfg.slave.gamma_H
        self.inbox = Inbox(MasterState, max_age_ns=int(cfg.safety.max_sample_age_s * 1e9))
        self.supervisor = Supervisor(cfg.safety, self.dt)
        safety = cfg.safety
        self._K_hold, self._B_hold = safety.hold_stiffness_N_per_m, safety.hold_damping_Ns_per_m
        # tick of the last fresh master sample (the watchdog counts from the start)
        self._fresh_k = 0
        self._U_last = (0.0, 0.0)
        # the command of the last tick, law or hold (where a resume glide starts from)
        self._U_prev = (0.0, 0.0)
        self._x_hold = (x, y)
        # the reference through link gaps, and the glide back after a hold
        self._ride = RideThrough(safety.coast_rest_s, safety.catchup_s, self.dt)
        self._ride_on = safety.enabled
        self._rest_s = safety.coast_rest_s
        self._glide: Glide | None = None
        # wave coupling: the slave integrates the velocity the waves command
        bil = cfg.bilateral
        self._wave = bil.mode == "wave"
        self._b = bil.wave_impedance_Ns_per_m
        self._drift_gain = bil.drift_gain_per_s
        self.wave = WavePort(bil, self.dt)
        self._x_cmd = (x, y)
        self._dx_cmd = (0.0, 0.0)
        self.trace = TraceBuffer(SLAVE_COLUMNS)
        self.safety = "RUN"
        self.k = 0
        self.sent = 0
        self._elbow = float(cfg.arm.elbow)
        # tdpa coupling: the slave port's passivity controller shapes the reference
        self.tdpa = TdpaReference(bil.tdpa_drift_gain_per_s) if bil.mode == "tdpa" else None
        # joint mode: the slave is a 2-link arm in joint space (slave_site/joint.py)
        self.joint = JointSlave(cfg, (x, y)) if cfg.slave.mode == "joint" else None
        self._fe = self.patient.force(0.0, *self.state)
        self._q = self.arm.ik(x, y, math.copysign(1.0, q2) if q2 else self._elbow)
        if self.joint is not None:
            self.state = self.joint.task_state()
            self._q = self.joint.state[:2]
        self._x_ref = (x, y)

    @property
    def t(self) -> float:
        """Simulation time of the current tick [s]."""
        return self.k * self.dt

    def outgoing(self, send_ns: int) -> bytes:
        """The state at t_k as a payload."""
        return encode(self.state_record(send_ns))

    def state_record(self, send_ns: int) -> SlaveState:
        """The state at t_k as a record (what `outgoing` encodes)."""
        x, y, dx, dy = self.state
        fb = self.inbox.latest
        self.sent += 1
        return SlaveState(
            self.k, self.boot_ns, self.t, send_ns,
            (x, y), (dx, dy), self._x_ref, self._fe,
            (self.impedance.H_hat[0], self.impedance.H_hat[1]), self._q,
            self.safety, -1 if fb is None else fb.seq,
            self.wave.out, self.wave.sent_energy_J,
            None if self.tdpa is None else self.tdpa.port.in_J,
        )  # fmt: skip

    def receive(self, payload: bytes, now_ns: int, attachment: bytes | None = None) -> None:
        """Offer one delivered master payload to the inbox; a new sample feeds the watchdog."""
        if self.inbox.offer(payload, now_ns, attachment):
            self._fresh_k = self.k

    def receive_record(self, msg: Any, now_ns: int) -> None:
        """Offer one delivered record: checked on a receiving thread (`Inbox.check`: the
        record or why it is dropped), or one that never crossed a wire (the in-process
        engine)."""
        if self.inbox.offer_record(msg, now_ns):
            self._fresh_k = self.k

    def request_stop(self) -> None:
        """Shutdown: the supervisor holds, ramps the force down, then stops."""
        self.supervisor.request_stop()

    def status(self) -> dict[str, object]:
        """The slave's status fields: its safety state."""
        return {"safety": self.safety}

    def report(self) -> dict[str, object]:
        """The slave's section of the site report."""
        return {"safety": self.supervisor.summary()}

    def finish(self, stop_requested: bool) -> None:
        """The slave never just stops driving the patient's arm: at the end of a run it
        brakes where it is; after a stop request it holds, ramps the force down and brakes
        (HOLD, then STOPPED) over the ticks it still runs (`winding_down`)."""
        if stop_requested:
            self.request_stop()
        else:
            self.supervisor.finish(self.t)
            self.safety = self.supervisor.state

    @property
    def winding_down(self) -> bool:
        return self.supervisor.state != STOPPED

    def events_since(self, cursor: int) -> tuple[list[tuple[float, str, str]], int]:
        """Safety transitions since `cursor`, as (t_s, text, level)."""
        new = self.supervisor.transitions[cursor:]
        events = [
            (
                tr.t_s,
                f"safety {tr.before} -> {tr.after} ({tr.reason}, link gap {tr.gap_s * 1e3:.0f} ms)",
                "WARN" if tr.after == HOLD else "INFO",
            )
            for tr in new
        ]
        return events, cursor + len(new)

    def _hold_command(
        self, x: float, y: float, dx: float, dy: float, fx: float, fy: float, w: float, alpha: float
    ) -> tuple[float, float]:
        """Compliant hold about the hold pose, compensating alpha of the patient's force,
        blended in (w) from the last command of the law."""
        K, B = self._K_hold, self._B_hold
        hx, hy = self._x_hold
        ux = -K * (x - hx) - B * dx - alpha * fx
        uy = -K * (y - hy) - B * dy - alpha * fy
        lx, ly = self._U_last
        return lx + w * (ux - lx), ly + w * (uy - ly)

    def _wave_reference(
        self, m: MasterState | None, xM: float, yM: float, fx: float, fy: float
    ) -> tuple[float, float, float, float, float, float]:
        """Wave mode: the reference is the integral of the velocity the waves command, pulled
        slowly towards the master's position against drift; computes the backward wave."""
        dt = self.dt
        u = (
            self.wave.incoming(None, None)
            if m is None
            else self.wave.incoming(m.wave, m.wave_energy_J)
        )
        (vx, vy), v = slave_port(self._b, u, (-fx, -fy))
        self.wave.send(v)
        cx, cy = self._x_cmd
        if m is not None and self._drift_gain > 0.0:
            vx += self._drift_gain * (xM - cx)
            vy += self._drift_gain * (yM - cy)
        px, py = self._dx_cmd
        self._dx_cmd = (vx, vy)
        self._x_cmd = (cx + vx * dt, cy + vy * dt)
        return cx, cy, vx, vy, (vx - px) / dt, (vy - py) / dt

    def _start_glide(
        self, ref: Reference, x: float, y: float, dx: float, dy: float, fx: float, fy: float
    ) -> Glide:
        """Back from a hold: δ at rest under today's force, and a glide onto `ref` from the
        arm's position, velocity and acceleration (that of the hold's last command, as the
        law with Ĥ would make it), so x̃ = 0, x̃̇ = 0 and the law's first command is the
        hold's: nothing jumps, whatever the patient is doing with the arm."""
        ddx, ddy = self.impedance.settle_deviation(fx, fy)
        Hx, Hy = self.impedance.H_hat
        Ux, Uy = self._U_prev
        ax = (Ux + fx) / Hx if Hx > MIN_H_HAT_FOR_GLIDE_KG else 0.0
        ay = (Uy + fy) / Hy if Hy > MIN_H_HAT_FOR_GLIDE_KG else 0.0
        origin = (x - ddx, y - ddy, dx, dy, ax, ay)
        duration = self.supervisor.glide_time(math.hypot(ref[0] - origin[0], ref[1] - origin[1]))
        return Glide(origin, self.k, duration, self._rest_s, self.dt)

    def step(self) -> None:
        """Impedance law at t_k on the newest master sample, RK4 to t_(k+1), one trace row."""
        dt = self.dt
        t = self.k * dt
        m = self.inbox.latest
        if m is None:
            xM, yM, dxM, dyM, ddxM, ddyM = self._hold
            master_seq, age_ms = -1.0, math.nan
        else:
            (xM, yM), (dxM, dyM), (ddxM, ddyM) = m.x_m, m.dx_mps, m.ddx_mps2
            master_seq, age_ms = float(m.seq), (t - m.t_sim_s) * 1e3
            if m.q_rad[1]:
                self._elbow = math.copysign(1.0, m.q_rad[1])
        received = (xM, yM, dxM, dyM)  # traced as received, before any resume blend
        state = self.state
        x, y, dx, dy = state
        fx, fy = self._fe
        if self._wave:
            xM, yM, dxM, dyM, ddxM, ddyM = self._wave_reference(m, xM, yM, fx, fy)
        elif self.tdpa is not None:
            xM, yM, dxM, dyM, ddxM, ddyM = self.tdpa(
                (xM, yM), (dxM, dyM), (ddxM, ddyM), (fx, fy),
                None if m is None else m.tdpa_energy_J, dt,
            )  # fmt: skip
        imp = self.impedance
        Hx, Hy = imp.H_hat  # Ĥ at t_k, before this tick's update
        joint = self.joint
        if joint is not None:
            Hx = Hy = math.nan  # no Ĥ in joint mode (slave_site/joint.py)
        sup = self.supervisor
        gap_s = None if m is None else (self.k - self._fresh_k) * dt
        before = sup.state
        safety = sup.update(t, gap_s, x, y, dx, dy, fx, fy)
        ride = self._ride_on and m is not None and not self._wave
        if safety in (HOLD, STOPPED):
            if before != safety and safety == HOLD:
                self._x_hold = (x, y)
            if ride:
                self._ride.snap(self._fresh_k, (xM, yM, dxM, dyM, ddxM, ddyM), m.seq)
            self._glide = None
            w, alpha = sup.hold_weights(t)
            Ux, Uy = self._hold_command(x, y, dx, dy, fx, fy, w, alpha)
            if joint is not None:
                joint.hold((Ux, Uy))
            (xm_x, xm_y), (dxm_x, dxm_y), s_x, s_y = self._x_hold, (0.0, 0.0), 0.0, 0.0
            cmd = (xm_x, xm_y, 0.0, 0.0)
        else:
            ref: Reference = (xM, yM, dxM, dyM, ddxM, ddyM)
            if ride:
                ref = self._ride.reference(self.k, self._fresh_k, ref, m.seq)
            if before == HOLD:
                self._glide = self._start_glide(ref, x, y, dx, dy, fx, fy)
            if self._glide is not None:
                glided = self._glide.at(self.k, ref)
                if glided is None:
                    self._glide = None
                else:
                    ref = glided
            xM, yM, dxM, dyM, ddxM, ddyM = ref
            cmd = (xM, yM, dxM, dyM)
            if joint is None:
                Ux, xm_x, dxm_x, _, _, s_x = imp.axis(0, xM, dxM, ddxM, x, dx, fx, dt)
                Uy, xm_y, dxm_y, _, _, s_y = imp.axis(1, yM, dyM, ddyM, y, dy, fy, dt)
                self._U_last = (Ux, Uy)
            else:
                (xm_x, xm_y), (dxm_x, dxm_y), (s_x, s_y) = joint.law(
                    imp, cmd, (ddxM, ddyM), state, (fx, fy), dt
                )
                # no task-space command: a hold starts from compensating the force
                Ux = Uy = math.nan
                self._U_last = (-fx, -fy)
        # the command of this tick (the joint slave's is joint torque: its hold starts from -f_e)
        self._U_prev = (Ux, Uy) if joint is None else self._U_last
        self.safety = safety
        V = lyapunov(self.H_true, (Hx, Hy), (s_x, s_y), self._gamma_H)
        q1, q2 = self._q
        self.trace.append(
            (
                t, x, y, dx, dy, xm_x, xm_y, dxm_x, dxm_y,
                *received, fx, fy, Hx, Hy, Ux, Uy,
                s_x, s_y, V, q1, q2,
                master_seq, age_ms, float(SAFETY_STATES.index(safety)),
                math.nan if gap_s is None else gap_s * 1e3, *cmd,
                *self._extra_columns(),
            )
        )  # fmt: skip
        force = self.patient.force
        if joint is not None:
            if safety == STOPPED:
                joint.brake()
            else:
                joint.step(force, t, dt)
            self.state = state = joint.task_state()
        elif safety == STOPPED:
            # braked where it stopped
            self.state = state = (x, y, 0.0, 0.0)
        else:
            self.state = state = step_end_effector(state, (Ux, Uy), self.H_true, force, t, dt)
        self.k += 1
        self._x_ref = (xm_x, xm_y)
        self._fe = force(self.k * dt, *state)
        if joint is not None:
            self._q = joint.state[:2]
        else:
            self._q = self.arm.ik(state[0], state[1], self._elbow)

    def _extra_columns(self) -> tuple[float, ...]:
        """The tdpa and joint-mode trace columns of this tick (zeros / NaN when unused)."""
        pc = self.tdpa
        if pc is None:
            tdpa = (0.0, 0.0, 0.0, 0.0)
        else:
            tdpa = (pc.port.last_gain, pc.port.dissipated_J, *pc.offset)
        j = self.joint
        if j is None:
            return (*tdpa, *joint_nan())
        _, _, w1, w2 = j.state
        return (*tdpa, *j.q_ref, w1, w2, *j.tau, j.w_sigma[0])
