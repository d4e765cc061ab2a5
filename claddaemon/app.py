"""Assemble and run one session from a Config: devices, controller, loop, record, telemetry."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import sys
import time
from pathlib import Path

from claddaemon.devices import DeviceError

from .cohort import find_patient, load_cohort
from .config import Config, ConfigError
from .control.design import DEFAULT_DESIGNS, ControllerDesign, DesignBasis, build_controllers
from .loop.clock import Clock, parse_speed
from .loop.daemon import ControlLoop
from .model import NOMINAL
from .scenario import PAPER, load_scenario
from .session import SessionPlan, Timing
from .study.metrics import METRICS

log = logging.getLogger("claddaemon")

# documented in cli.EXIT_CODES; deploy/claddaemon@.service restarts only what resumes (1, 3, a signal)
EXIT_OK, EXIT_CONFIG, EXIT_DEVICE, EXIT_INTERRUPTED, EXIT_OVERRUN, EXIT_SUMMARY = 0, 2, 3, 4, 5, 6


def design_from_config(cfg: Config) -> ControllerDesign:
    kind = cfg.session.controller
    d = DEFAULT_DESIGNS[kind]
    rho = cfg.controller.rho or d.rho
    KI = cfg.controller.KI or d.KI
    try:
        return ControllerDesign(kind, rho if kind != "pid" else None, KI if kind == "ilqg" else 0.0)
    except ValueError as e:
        raise ConfigError(f"[controller]: {e}") from None


def build_session(cfg: Config):
    """Resolve patient, scenario, timing, plan and controller; raise ConfigError on bad input."""
    s = cfg.session
    try:
        cohort = load_cohort(s.cohort or None) if (s.cohort or s.patient != "nominal") else []
        patient = find_patient(s.patient, cohort) if s.patient != "nominal" else NOMINAL
        scenario = load_scenario(s.scenario) if s.scenario else PAPER
        scenario = scenario.replace(duration_min=s.duration_min) if s.duration_min != scenario.duration_min else scenario
        timing = Timing(s.Tu_s, s.Ty_s or None, s.V)
        plan = SessionPlan(scenario, timing)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    design = design_from_config(cfg)
    basis = DesignBasis(q_reading=cfg.controller.q_reading, noise_model=scenario.noise_model,
                        kf_input=cfg.controller.kf_input)
    u_max = s.u_max_mg_kg_min * patient.weight
    est = cfg.controller.estimator
    [(ctrl, _)] = build_controllers([design], timing.Tu, timing.Ty, s.V, [u_max], basis,
                                    "filterpy" if (est == "filterpy" and design.kind != "pid") else "steady")
    return patient, scenario, timing, plan, design, ctrl, u_max


current_loop: list = []  # the running ControlLoop(s)


class DeviceEvents:
    """Where device adapters report link events: the ControlLoop's record once it exists, the log before."""

    def __init__(self, clock: Clock):
        self.clock = clock
        self.loop = None

    def __call__(self, level: str, kind: str, message: str, data: dict | None = None) -> None:
        if self.loop is None:
            (log.warning if level == "WARN" else log.info)("%s: %s", kind, message)
            return
        try:
            t = float(self.clock.now())
        except Exception:  # clock not started yet
            t = 0.0
        self.loop.event(t, level, kind, message, data)


def basis_model(cfg: Config, scenario):
    return DesignBasis(q_reading=cfg.controller.q_reading, noise_model=scenario.noise_model,
                       kf_input=cfg.controller.kf_input).model


def build_safety(cfg: Config, timing, u_max: float, model):
    """The supervisor and marker validator from [safety] (claddaemon.safety.SafetyConfig fields)."""
    from .safety import MarkerValidator, SafetyConfig, SafetySupervisor

    d = {"marker_period_min": timing.Ty, "on_exit": cfg.pump.on_exit, **cfg.safety}
    try:
        sc = SafetyConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"[safety]: {e}") from None
    return SafetySupervisor(sc, u_max, lambda y: float(model.u_for_y(y))), MarkerValidator(sc)


STATUS_HEADER = ("# status every {every} tick(s): t = session time; y = marker (0-1; n/a = no valid sample); "
                 "sp = set point; u_c = the controller's requested rate; u = the rate the pump was commanded "
                 "after the safety supervisor (mg/min); mode = supervisor mode; ALARMS = active alarm kinds")


class StatusLine:
    """Compact per-tick status line on stdout, after a header saying what its columns are."""

    def __init__(self, every: int, stream=sys.stdout):
        self.every = max(1, every)
        self.stream = stream
        self._header = False

    def __call__(self, k, t, y, y_sp, u_c, u, mode, alarms=()):
        alarms = tuple(alarms)
        changed = alarms != getattr(self, "_last_alarms", ())
        self._last_alarms = alarms
        if k % self.every and not changed:
            return
        if not self._header:
            self.stream.write(STATUS_HEADER.format(every=self.every) + "\n")
            self._header = True
        ys = f"{y:6.3f}" if math.isfinite(y) else "   n/a"
        ucs = f"{u_c:7.2f}" if math.isfinite(u_c) else "    n/a"
        al = f"  ALARMS: {', '.join(alarms)}" if alarms else ""
        self.stream.write(f"t={t:7.2f} min  y={ys} sp={y_sp:5.3f}  u_c={ucs}  u={u:6.2f} mg/min  {mode:<9}{al}\n")
        self.stream.flush()


def config_from_dict(d: dict) -> Config:
    """A Config from Config.to_dict() output (e.g. the one stored in a session record)."""
    cfg = Config()
    for section, table in d.items():
        for key, value in (table or {}).items():
            cfg.set(section, key, value, where="recorded config")
    return cfg


async def run_session(cfg: Config, sim: bool = True, quiet: bool = False,
                      new_session: bool = False) -> tuple[int, dict]:
    """Run one session; returns (exit code, summary dict).

    A session ends once.  With a record whose last session was interrupted
    (no end: the daemon was killed or crashed), that session is resumed: its
    recorded configuration, controller and safety state, dose so far; the
    supervisor starts safe (hold within the grace period, else fall-back) and
    closed loop resumes bumplessly.  A record whose last session ended
    (completed, or stopped by the operator / SIGTERM) is refused unless
    new_session (--new-session) asks for a new one.  Every output path and
    value is checked before that (ConfigError).
    """
    from .preflight import check_outputs, check_pace

    record = None
    resume = None
    check_outputs(cfg)
    stack = contextlib.AsyncExitStack()
    async with stack:
        if cfg.output.record:
            from .record import RecordError, SessionRecord

            speed0 = parse_speed(cfg.session.speed)
            try:
                record = SessionRecord(cfg.output.record, synchronous="NORMAL" if math.isinf(speed0) else "FULL")
            except RecordError as e:
                raise ConfigError(str(e)) from None
            stack.callback(record.close)
            resume = _session_to_resume(record, new_session)
            if resume is not None:
                out = cfg.output
                asked = cfg.to_dict()
                cfg = config_from_dict(resume.config)
                cfg.output = out
                overridden = resume_overrides(asked, cfg.to_dict())
        patient, scenario, timing, plan, design, ctrl, u_max = build_session(cfg)
        speed = parse_speed(cfg.session.speed)
        check_pace(cfg, speed, timing.Tu_s)
        clock = Clock(speed)
        telemetry = None
        summary: dict = {}
        code = EXIT_OK
        device_events = DeviceEvents(clock)
        monitor, pump, sim_clock, bed = await open_devices(cfg, stack, sim, patient, scenario, timing, clock,
                                                           device_events)
        model = basis_model(cfg, scenario)
        sup, validator = build_safety(cfg, timing, u_max, model)
        history = None
        if resume is not None:
            history = record.tick_arrays(resume.id)
            sup = _restored_supervisor(cfg, timing, u_max, model, resume, history)
            if bed is not None and cfg.transport.kind == "embedded":
                _replay(bed, history)
        if cfg.output.rerun != "off":
            from .telemetry import Telemetry

            try:
                if cfg.output.rerun == "save":  # private before the recorder writes into it
                    import os

                    os.close(os.open(cfg.output.rerun_target, os.O_WRONLY | os.O_CREAT, 0o600))
                    os.chmod(cfg.output.rerun_target, 0o600)
                telemetry = Telemetry(cfg.output.rerun, cfg.output.rerun_target or None, bed=cfg.session.bed)
            except (OSError, ValueError, RuntimeError) as e:
                raise ConfigError(f"[output] rerun = {cfg.output.rerun!r}, rerun_target = "
                                  f"{cfg.output.rerun_target!r} (--rerun): {e}") from None
            stack.callback(telemetry.close)
        if resume is None and record is not None:
            record.start_session(cfg.to_dict(), design.label, patient.id, cfg.session.seed)
        every = cfg.output.status_every or (120 if math.isinf(speed) else 1)
        status = None if quiet else StatusLine(every)
        loop_ = ControlLoop(plan, ctrl, monitor, pump, u_max, clock, sup, validator, sim_clock, record=record,
                            telemetry=telemetry, status=status, commands=cfg.sim.commands)
        device_events.loop = loop_
        start_k = 0
        if resume is not None:
            loop_._wall_last = float(resume.last_tick["wall_s"])
            start_k = loop_.restore(resume.last_tick, history)
            loop_.event(resume.last_tick["t_min"], "WARN", "resumed",
                        f"session {resume.id} resumed at tick {start_k} (mode {sup.mode}, dose so far "
                        f"{sup.dose_total:.1f} mg, rate {loop_.u_applied:.3f} mg/min)")
            if overridden:
                msg = (f"session {resume.id} resumes with its recorded configuration; ignored from this "
                       f"command line / --config: {'; '.join(overridden)}")
                print(f"claddaemon: {msg}", file=sys.stderr)
                loop_.event(resume.last_tick["t_min"], "WARN", "resume_overrides", msg, {"ignored": overridden})
        if cfg.transport.ctl_listen:  # operator commands (claddaemon ctl) over zenoh
            from .ctl_server import open_ctl_server

            await open_ctl_server(cfg, stack, loop_)
        current_loop.append(loop_)
        aloop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                aloop.add_signal_handler(sig, loop_.request_stop, signal.Signals(sig).name)
        try:
            res = await loop_.run(start_k)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    aloop.remove_signal_handler(sig)
            await loop_.shutdown()
            current_loop.remove(loop_)
        if res.stopped_by != "completed":
            code = EXIT_INTERRUPTED
        elif res.overruns:
            code = EXIT_OVERRUN  # ran to its end, but without every tick: the speed was not held
        m = {k: (v if math.isfinite(v) else None) for k, v in res.metrics().items()}  # JSON null, not NaN
        summary = {
            "controller": design.kind, "design": design.label, "patient": patient.id, "seed": cfg.session.seed,
            "ticks": res.ticks, "overruns": res.overruns, "sim_minutes": res.k_end * timing.Tu,
            "wall_s": res.wall_s, **{k: m[k] for k in METRICS},
            "alarms": res.alarms, "stopped_by": res.stopped_by, "Tu_s": timing.Tu_s, "V": timing.V,
            "speed": cfg.session.speed, "transport": cfg.transport.kind, "resumed": resume is not None,
            "dose_mg": sup.dose_total, "delivered_mg": _delivered_mg(loop_, cfg),
            "achieved_speed": res.ticks_run * timing.Tu_s / res.wall_s if res.wall_s > 0 else None,
        }
        if m["inacc"] is None:
            summary["metrics_note"] = _no_metrics_reason(res, plan)
        if record is not None:
            record.end_session(summary, status="completed" if res.stopped_by == "completed" else "aborted")
    if cfg.output.summary_json:
        try:
            write_private(cfg.output.summary_json, json.dumps(summary, indent=2, default=float))
        except OSError as e:
            print(f"claddaemon: the session ended but its summary could not be written to "
                  f"{cfg.output.summary_json!r} ({e.strerror or e}); it is in the record"
                  f"{' ' + repr(cfg.output.record) if cfg.output.record else ' (none: no --record)'}", file=sys.stderr)
            code = EXIT_SUMMARY
    return code, summary


def resume_overrides(asked: dict, recorded: dict) -> list[str]:
    """Settings (other than [output]) where the configuration asked for differs from the recorded
    one a resumed session keeps: ["session.speed = '1' (recorded '60')", ...]."""
    out = []
    for sec, table in asked.items():
        if sec == "output":
            continue
        for key, v in (table or {}).items():
            r = (recorded.get(sec) or {}).get(key)
            if v != r:
                out.append(f"{sec}.{key} = {v!r} (recorded {r!r})")
    return out


def _no_metrics_reason(res, plan) -> str:
    """Why a session has no inaccuracy/bias: it needs >= 2 closed-loop ticks with a valid marker."""
    t_end = res.k_end * plan.timing.Tu
    induction = plan.scenario.induction_min
    if not any(res.closed):
        return (f"the session stopped ({res.stopped_by}) at t = {t_end:.2f} min, before the loop closed "
                f"(open-loop induction lasts {induction:g} min): no closed-loop metrics")
    return "fewer than 2 closed-loop ticks with a valid marker: no closed-loop metrics"


def summary_line(summary: dict) -> str:
    """The one-line session summary printed at the end (also with -q)."""
    head = (f"session {summary['design']} patient {summary['patient']}: {summary['ticks']} ticks, "
            f"{summary['sim_minutes']:.1f} min in {summary['wall_s']:.2f} s wall; ")
    if summary.get("inacc") is None:
        perf = summary.get("metrics_note", "no closed-loop metrics")
        if summary.get("uavg") is not None:
            perf += f", u_avg {summary['uavg']:.3f} mg/min"
    else:
        perf = (f"inacc {summary['inacc']:.2f} %, bias {summary['bias']:.2f} %, "
                f"u_avg {summary['uavg']:.3f} mg/min")
    return (head + perf + f", dose {summary['dose_mg']:.1f} mg, overruns {summary['overruns']}, "
            f"alarms {len(summary['alarms'])}, stopped by {summary['stopped_by']}")
def write_private(path: str | Path, text: str) -> None:
    """Write a file atomically (temporary file + rename), readable by its owner only (0600)."""
    import os
    import tempfile

    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent if str(p.parent) else ".", prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _session_to_resume(record, new_session: bool):
    """The record's interrupted session to resume, or None to start a new one; ConfigError if the last
    session ended (a session ends once: it is never resumed or restarted) and new_session is False."""
    last = record.sessions()[-1:] or [None]
    last = last[0]
    if last is None:
        return None
    if last.ended_wall is None:
        if new_session:
            raise ConfigError(f"{record.path}: session {last.id} was interrupted (not ended) and resumes when "
                              "re-run without --new-session; to start another patient use a new --record file")
        if last.n_ticks == 0:  # nothing was infused: nothing to resume
            record.abort_session(last.id, "interrupted before its first tick")
            return None
        return record.resume_last_session()
    if last.n_ticks == 0 or new_session:
        return None
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(last.ended_wall))
    why = (last.summary or {}).get("stopped_by", last.status)
    raise ConfigError(f"{record.path}: session {last.id} (patient {last.patient}) ended at {when} ({last.status}, "
                      f"{why}) and is never resumed or restarted; to start a new session on this record pass "
                      "--new-session (or use a new --record file)")


def _delivered_mg(loop_, cfg) -> float | None:
    """The pump's own read-back of the volume it infused (mL) x the drug concentration (mg/mL)."""
    st = loop_.last_status
    if st is None or not math.isfinite(st.volume_ml):
        return None
    return st.volume_ml * cfg.pump.concentration_mg_ml


def _restored_supervisor(cfg, timing, u_max, model, info, history):
    """The supervisor of an interrupted session; the rolling-hour dose ring is rebuilt from the ticks
    as the supervisor accounted them: tick i's read-back rate u_i over [t_i, t_{i+1}) (its window of
    T_u, then any time no tick covered), the last tick's decided rate over its T_u."""
    from .safety import SafetySupervisor
    from .safety.supervisor import dose_pieces

    state = dict(info.last_tick["extra"]["sup"])
    t_last = float(info.last_tick["t_min"])
    Tu = timing.Tu
    t_all = [float(t) for t in history["t_min"]]
    ring = []
    for i, (t, u, extra) in enumerate(zip(t_all, history["u"], history["extra"])):
        if i + 1 < len(t_all):
            t1 = t_all[i + 1]
            if t1 <= t_last - 60.0:
                continue
            rate = 0.0 if not math.isfinite(float(u)) else float(u)
            ring.append([t, rate * min(Tu, t1 - t)])
            if t1 - t > Tu * (1 + 1e-9):
                ring.extend([list(p) for p in dose_pieces(t + Tu, t1, rate, Tu)])
        else:  # the last tick: the supervisor's own decided rate (its "rate" in the recorded state)
            ring.append([t, float(state["rate"]) * Tu])
    state["dose_ring"] = [e for e in ring if e[0] > t_last - 60.0]
    sc = build_safety(cfg, timing, u_max, model)[0].config
    try:
        return SafetySupervisor.from_state(sc, u_max, lambda y: float(model.u_for_y(y)), state)
    except ValueError as e:
        raise ConfigError(f"session {info.id}: {e}") from None


def _replay(bed, history) -> None:
    """Bring an in-process simulated patient to the recorded state: the recorded rates, tick by tick."""
    for t, u in zip(history["t_min"], history["u"]):
        bed.advance_to(float(t))
        bed.rate = float(u)
        bed.running = bed.rate > 0


async def open_devices(cfg: Config, stack: contextlib.AsyncExitStack, sim: bool, patient, scenario, timing,
                       clock: Clock | None = None, events=None):
    """(monitor, pump, sim_clock, bed) for the configured transport; sim_clock and bed None for real devices."""
    kind = cfg.transport.kind
    bed = None
    if sim:
        from sim_devices.bed import SimBed

        for key in ("pump_port", "monitor_port"):  # e.g. a bed's --config reused for a simulation
            if getattr(cfg.transport, key):
                print(f"claddaemon: --sim: [transport] {key} = {getattr(cfg.transport, key)!r} is not used "
                      "(the devices are simulated)", file=sys.stderr)

        bed = SimBed(patient, scenario, timing, cfg.session.seed, cfg.pump.concentration_mg_ml)
        for f in cfg.sim.faults:
            bed.inject(f["kind"], f["t_start"], f["t_end"], f.get("value"))
    if kind == "embedded":
        if bed is None:
            raise ConfigError("transport 'embedded' runs only with --sim (real devices need --transport zenoh or serial)")
        from adapters.embedded import EmbeddedBed

        eb = EmbeddedBed(bed)
        return eb.monitor, eb.pump, eb.clock, bed
    if kind == "zenoh":
        from .transports import open_zenoh

        return (*await open_zenoh(cfg, stack, bed), bed)
    if kind == "serial":
        from .transports import open_serial

        return (*await open_serial(cfg, stack, bed, clock=clock, events=events,
                                   u_max=cfg.session.u_max_mg_kg_min * patient.weight), bed)
    raise ConfigError(f"[transport] kind {kind!r}")


def main_run(cfg: Config, sim: bool, quiet: bool = False, new_session: bool = False) -> int:
    import os

    old_umask = os.umask(0o077)  # records, WAL/SHM, summaries, .rrd, captures: owner only (patient data)
    try:
        code, summary = asyncio.run(run_session(cfg, sim, quiet, new_session))
    except ConfigError as e:
        print(f"claddaemon: configuration error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except DeviceError as e:
        print(f"claddaemon: device error: {e}", file=sys.stderr)
        return EXIT_DEVICE
    finally:
        os.umask(old_umask)
    print(summary_line(summary))  # also with -q: -q silences the per-tick status lines only
    if code == EXIT_OVERRUN:
        ach = summary.get("achieved_speed")
        print(f"claddaemon: the loop could not hold --speed {summary['speed']}: {summary['overruns']} overruns, "
              f"{summary['ticks']} of {round(summary['sim_minutes'] * 60 / summary['Tu_s'])} ticks run"
              f"{f', achieved speed {ach:.4g} x' if ach else ''}; use a lower --speed or 'max' (lock-step)",
              file=sys.stderr)
    return code
