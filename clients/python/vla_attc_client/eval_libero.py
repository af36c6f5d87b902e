"""Closed loop in LIBERO against ``vla-attc serve``: the paper's success-rate table.

    python -m vla_attc_client.eval_libero --target HOST:PORT --suite libero_10 \\
        --episodes 50 --envs 4 --modes never,auto,always --json report.json --video videos/

Per clutch mode (run one after the other, on the same tasks, init states and seeds), every
selected task of the suite runs ``--episodes`` episodes (episode i starts from the task's
fixed init state i % 50, as LeRobot's eval). ``--envs`` LIBERO environments run at once,
each in its own process with its own ``PolicyClient`` connection: one robot each, and the
server's scheduler batches them. Each env asks the policy for a chunk (``Act`` with the
mode) and executes its first ``--replan-every`` actions before asking again, until the task
succeeds or ``--max-steps`` (default: LeRobot's per-suite limit) actions ran. Observations
and actions follow LeRobot's LIBERO conventions (``vla_attc_client.libero_env``).

The report: success rate per task and per suite for each mode, the deliberation rate, the
control frequency (policy calls and actions per second, over all envs and per env), Act
latency p50 / p99 (client round trip and the server's own), where the time went (sim vs
policy). Progress goes to stderr. ``--json FILE`` is rewritten as episodes end (at most every 10 s), so a
Ctrl-C (or a kill) keeps what is done; Ctrl-C stops the episodes in flight at their next
step and writes the partial report (``"partial": true``); a second Ctrl-C stops at once.

Exit status: 0 when every episode ran without error, 1 when any failed with an error (a
policy call that failed after retries, an env that crashed), 130 when interrupted, 2 for a
bad command line or an unreachable server.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

MODES = ("never", "auto", "always")
RETRYABLE = ("Unavailable", "ResourceExhausted", "DeadlineExceeded")


# -- settings -------------------------------------------------------------------------------


@dataclass
class Settings:
    target: str
    suite: str
    tasks: list[int]
    episodes: int
    envs: int
    max_steps: int
    modes: list[str]
    replan_every: int
    seed: int
    image_size: int
    hard_reset: bool
    num_candidates: Optional[int] = None
    threshold: Optional[float] = None
    percentile: Optional[float] = None
    num_steps: Optional[int] = None
    selector: Optional[str] = None
    timeout: float = 60.0
    token: Optional[str] = None
    tls_ca: Optional[str] = None
    tls_server_name: Optional[str] = None
    cameras: dict[str, str] = field(default_factory=dict)
    video_dir: Optional[str] = None
    first_init_state: int = 0

    def public(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("token")
        d["auth"] = self.token is not None
        return d


def parse_tasks(spec: Optional[str], n: int) -> list[int]:
    """``0,3,5-7`` -> [0, 3, 5, 6, 7]; None -> every task."""
    if spec is None or spec.strip() in ("", "all"):
        return list(range(n))
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            lo, hi = int(a), int(b)
            if hi < lo:
                raise ValueError(f"bad task range '{part}'")
            out.extend(range(lo, hi + 1))
        else:
            out.append(int(part))
    for t in out:
        if not 0 <= t < n:
            raise ValueError(f"task {t} out of range (the suite has tasks 0..{n - 1})")
    return sorted(set(out))


def mixed_seed(*parts: int) -> int:
    """A stable 63-bit seed from integers (the same in every mode, every run)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(2, np.uint32).view(np.uint64)[0] >> 1)


# -- statistics -----------------------------------------------------------------------------


def percentile(values: Sequence[float], q: float) -> Optional[float]:
    if not values:
        return None
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def _rate(a: float, b: float) -> Optional[float]:
    return None if b <= 0 else a / b


def summarize_mode(mode: str, episodes: list[dict[str, Any]], tasks: list[dict[str, Any]], wall_s: float) -> dict[str, Any]:
    """One mode's row of the report from its episode records (errored / interrupted episodes
    count in ``errors`` / ``interrupted`` only, not in the success rates)."""
    done = [e for e in episodes if not e.get("error") and not e.get("interrupted")]
    per_task = []
    for t in tasks:
        eps = [e for e in done if e["task_id"] == t["task_id"]]
        k = sum(1 for e in eps if e["success"])
        per_task.append(
            {
                "task_id": t["task_id"],
                "name": t["name"],
                "episodes": len(eps),
                "successes": k,
                "success_rate": _rate(k, len(eps)),
            }
        )
    ran = [e for e in episodes if e["policy_calls"] > 0]
    lat = [x for e in ran for x in e["latency_ms"]]
    srv = [x for e in ran for x in e["server_ms"]]
    unc = [x for e in ran for x in e["uncertainty"]]
    calls = sum(e["policy_calls"] for e in ran)
    delib = sum(e["deliberations"] for e in ran)
    steps = sum(e["steps"] for e in ran)
    sim = sum(e["sim_s"] for e in ran)
    pol = sum(e["policy_s"] for e in ran)
    srv_s = sum(e["server_s"] for e in ran)
    loop = sum(e["loop_s"] for e in ran)
    k = sum(1 for e in done if e["success"])
    return {
        "mode": mode,
        "episodes": len(done),
        "successes": k,
        "success_rate": _rate(k, len(done)),
        "per_task": per_task,
        "policy_calls": calls,
        "deliberations": delib,
        "deliberation_rate": _rate(delib, calls),
        "env_steps": steps,
        "wall_s": wall_s,
        # all envs together, over the mode's wall clock (resets and env builds included)
        "policy_calls_per_s": _rate(calls, wall_s),
        "actions_per_s": _rate(steps, wall_s),
        # one env's control loop (policy + sim, resets excluded): what one robot gets
        "per_env": {
            "policy_calls_per_s": _rate(calls, loop),
            "actions_per_s": _rate(steps, loop),
        },
        "latency_ms": {"p50": percentile(lat, 50), "p99": percentile(lat, 99), "mean": _mean(lat), "max": max(lat) if lat else None},
        "server_ms": {"p50": percentile(srv, 50), "p99": percentile(srv, 99), "mean": _mean(srv)},
        "uncertainty": {"p50": percentile(unc, 50), "mean": _mean(unc)},
        "time_s": {
            "loop": loop,
            "sim": sim,
            "policy": pol,
            "server": srv_s,
            "reset": sum(e["reset_s"] for e in episodes),
            "video": sum(e["video_s"] for e in episodes),
        },
        # shares of the control loop's time: stepping + rendering the sim vs waiting on Act
        "sim_share": _rate(sim, loop),
        "policy_share": _rate(pol, loop),
        "server_share": _rate(srv_s, loop),
        "errors": sum(1 for e in episodes if e.get("error")),
        "interrupted": sum(1 for e in episodes if e.get("interrupted")),
        "retries": sum(e.get("retries", 0) for e in episodes),
    }


def _mean(v: Sequence[float]) -> Optional[float]:
    return float(np.mean(v)) if v else None


def suite_summary(modes: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return {m: r["success_rate"] for m, r in modes.items()}


# -- the table ------------------------------------------------------------------------------


def _pct(x: Optional[float]) -> str:
    return "-" if x is None else f"{100.0 * x:.1f}%"


def _num(x: Optional[float], fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def format_table(report: dict[str, Any]) -> str:
    modes = list(report["modes"])
    s = report["settings"]
    lines = []
    title = (
        f"LIBERO {s['suite']}: {len(s['tasks'])} task(s) x {s['episodes']} episode(s), max {s['max_steps']} steps, "
        f"replan every {s['replan_every']}, {s['envs']} env(s), {s['image_size']} px"
    )
    if report.get("partial"):
        title += "  [PARTIAL]"
    lines.append(title)
    w = 52
    head = f"{'task':<{w}}" + "".join(f"{m.upper():>14}" for m in modes)
    lines.append(head)
    lines.append("-" * len(head))
    for t in report["tasks"]:
        label = f"{t['task_id']:>2} {t['language']}"
        if len(label) > w - 1:
            label = label[: w - 4] + "..."
        cells = []
        for m in modes:
            cell = next(r for r in report["modes"][m]["per_task"] if r["task_id"] == t["task_id"])
            cells.append(f"{_pct(cell['success_rate'])} ({cell['successes']}/{cell['episodes']})")
        lines.append(f"{label:<{w}}" + "".join(f"{c:>14}" for c in cells))
    lines.append("-" * len(head))

    def row(name: str, fn: Any) -> None:
        lines.append(f"{name:<{w}}" + "".join(f"{fn(report['modes'][m]):>14}" for m in modes))

    row(f"{s['suite']} success rate", lambda r: _pct(r["success_rate"]))
    row("episodes (errors / interrupted)", lambda r: f"{r['episodes']} ({r['errors']}/{r['interrupted']})")
    row("deliberation rate", lambda r: _pct(r["deliberation_rate"]))
    row("policy calls/s, all envs", lambda r: _num(r["policy_calls_per_s"]))
    row("actions/s, all envs", lambda r: _num(r["actions_per_s"]))
    row("policy calls/s, per env", lambda r: _num(r["per_env"]["policy_calls_per_s"]))
    row("actions/s, per env (control Hz)", lambda r: _num(r["per_env"]["actions_per_s"]))
    row("Act latency p50 / p99 (ms)", lambda r: f"{_num(r['latency_ms']['p50'], '{:.0f}')}/{_num(r['latency_ms']['p99'], '{:.0f}')}")
    row("server total p50 / p99 (ms)", lambda r: f"{_num(r['server_ms']['p50'], '{:.0f}')}/{_num(r['server_ms']['p99'], '{:.0f}')}")
    row("time in sim / in Act", lambda r: f"{_pct(r['sim_share'])}/{_pct(r['policy_share'])}")
    row("policy calls / env steps", lambda r: f"{r['policy_calls']}/{r['env_steps']}")
    return "\n".join(lines)


# -- one env process ------------------------------------------------------------------------


def _policy_error_name(e: BaseException) -> str:
    return type(e).__name__


def run_episode(
    env: Any,
    client: Any,
    settings: Settings,
    mode: str,
    task_id: int,
    episode: int,
    cameras: dict[str, str],
    stop: Any,
    progress: Any = None,
) -> dict[str, Any]:
    """One closed-loop episode; returns its record (see ``summarize_mode`` for the fields)."""
    from . import libero_env as le

    init_state = settings.first_init_state + episode
    env_seed = mixed_seed(settings.seed, task_id, episode) % (2**32)
    rec: dict[str, Any] = {
        "mode": mode,
        "task_id": task_id,
        "episode": episode,
        "init_state": init_state % len(env.init_states),
        "env_seed": env_seed,
        "success": False,
        "steps": 0,
        "max_steps": settings.max_steps,
        "policy_calls": 0,
        "deliberations": 0,
        "latency_ms": [],
        "server_ms": [],
        "uncertainty": [],
        "triggered": [],
        "sim_s": 0.0,
        "policy_s": 0.0,
        "server_s": 0.0,
        "reset_s": 0.0,
        "video_s": 0.0,
        "loop_s": 0.0,
        "retries": 0,
        "error": None,
        "interrupted": False,
        "video": None,
        "pid": os.getpid(),
    }
    video = None
    if settings.video_dir:
        from .libero_video import EpisodeVideo

        video = EpisodeVideo(Path(settings.video_dir) / mode)
    t = time.perf_counter()
    raw = env.reset(init_state, seed=env_seed)
    rec["reset_s"] = time.perf_counter() - t
    loop_t0 = time.perf_counter()
    decision = None
    try:
        while rec["steps"] < settings.max_steps and not rec["success"]:
            if stop.is_set():
                rec["interrupted"] = True
                break
            obs = le.policy_observation(env.observation(raw), cameras)
            seed = mixed_seed(settings.seed, task_id, episode, rec["policy_calls"])
            tries = 0
            while True:
                t = time.perf_counter()
                try:
                    r = client.act(
                        obs,
                        mode=mode,
                        num_candidates=settings.num_candidates,
                        seed=seed,
                        timeout=settings.timeout,
                        threshold=settings.threshold,
                        percentile=settings.percentile,
                        num_steps=settings.num_steps,
                        selector=settings.selector,
                    )
                    break
                except Exception as e:  # noqa: BLE001
                    rec["policy_s"] += time.perf_counter() - t
                    if _policy_error_name(e) in RETRYABLE and tries < 3 and not stop.is_set():
                        tries += 1
                        rec["retries"] += 1
                        time.sleep(0.2 * 2**tries)
                        continue
                    raise
            dt = time.perf_counter() - t
            d = r.deliberation
            rec["policy_calls"] += 1
            rec["policy_s"] += dt
            rec["server_s"] += r.timing.total_us / 1e6
            rec["latency_ms"].append(dt * 1e3)
            rec["server_ms"].append(r.timing.total_us / 1e3)
            rec["uncertainty"].append(float(d.uncertainty))
            rec["triggered"].append(bool(d.triggered))
            rec["deliberations"] += int(bool(d.triggered))
            if video is not None:
                from .libero_video import Decision

                decision = Decision(mode, rec["policy_calls"], bool(d.triggered), float(d.uncertainty), float(d.threshold), int(d.candidates), int(d.winner))
            chunk = np.asarray(r.actions)
            for a in chunk[: settings.replan_every]:
                t = time.perf_counter()
                raw, success, done = env.step(a)
                rec["sim_s"] += time.perf_counter() - t
                rec["steps"] += 1
                if progress is not None:
                    progress.value += 1
                if video is not None:
                    tv = time.perf_counter()
                    o = env.observation(raw)
                    from .libero_video import compose_frame

                    video.add(
                        compose_frame(
                            [o[k] for k in sorted(o) if k.startswith(le.IMAGE_PREFIX)],
                            rec["steps"],
                            settings.max_steps,
                            decision,
                            success,
                        )
                    )
                    rec["video_s"] += time.perf_counter() - tv
                if success:
                    rec["success"] = True
                    break
                if rec["steps"] >= settings.max_steps or done:
                    break
            else:
                if len(chunk) == 0:
                    raise RuntimeError("the policy returned an empty chunk")
            if done and not rec["success"]:
                break
    except Exception as e:  # noqa: BLE001
        rec["error"] = f"{type(e).__name__}: {e}"
    rec["loop_s"] = time.perf_counter() - loop_t0 - rec["video_s"]
    if video is not None:
        tv = time.perf_counter()
        outcome = "success" if rec["success"] else ("error" if rec["error"] else ("interrupted" if rec["interrupted"] else "fail"))
        name = f"task{task_id:02d}_ep{episode:03d}_{outcome}.mp4"
        try:
            if video.frames:
                rec["video"] = str(video.finish(name))
            else:
                video.abort()
        except Exception as e:  # noqa: BLE001
            rec["error"] = rec["error"] or f"video: {type(e).__name__}: {e}"
        rec["video_s"] += time.perf_counter() - tv
    return rec


def worker_main(index: int, settings: Settings, cameras: dict[str, str], jobs: Any, results: Any, stop: Any, progress: Any) -> None:
    """One env process: its own LIBERO env and its own PolicyClient connection."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it sets `stop`
    try:
        from . import libero_env as le
        from .client import PolicyClient

        le.prepare_runtime()
        client = PolicyClient(settings.target, token=settings.token, tls_ca=settings.tls_ca, tls_server_name=settings.tls_server_name)
        suite = le.get_suite(settings.suite)
    except Exception as e:  # noqa: BLE001
        results.put(("fatal", index, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
        return
    env = None
    env_task = None
    try:
        while True:
            job = jobs.get()
            if job is None:
                break
            mode, task_id, episode = job
            if stop.is_set():
                results.put(("skipped", index, job))
                continue
            results.put(("start", index, job))
            try:
                t = time.perf_counter()
                if env_task != task_id:
                    if env is not None:
                        env.close()
                        env = None
                    env = le.LiberoTaskEnv(settings.suite, task_id, image_size=settings.image_size, hard_reset=settings.hard_reset, suite=suite)
                    env_task = task_id
                build_s = time.perf_counter() - t
                rec = run_episode(env, client, settings, mode, task_id, episode, cameras, stop, progress)
                rec["reset_s"] += build_s
                rec["worker"] = index
            except Exception as e:  # noqa: BLE001 - the env crashed: report it, build a new one
                rec = {"mode": mode, "task_id": task_id, "episode": episode, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(), "worker": index}
                if env is not None:
                    env.close()
                env, env_task = None, None
            results.put(("episode", index, rec))
    finally:
        if env is not None:
            env.close()
        client.close()
        results.put(("exit", index, None))


# -- the run --------------------------------------------------------------------------------


def _empty_record(rec: dict[str, Any]) -> dict[str, Any]:
    base = {
        "success": False, "steps": 0, "policy_calls": 0, "deliberations": 0, "latency_ms": [], "server_ms": [],
        "uncertainty": [], "triggered": [], "sim_s": 0.0, "policy_s": 0.0, "server_s": 0.0, "reset_s": 0.0,
        "video_s": 0.0, "loop_s": 0.0, "retries": 0, "interrupted": False, "video": None,
    }
    base.update(rec)
    return base


class Run:
    def __init__(self, settings: Settings, info: Any, tasks: list[dict[str, Any]], json_path: Optional[str], quiet: bool = False) -> None:
        self.s = settings
        self.info = info
        self.tasks = tasks
        self.json_path = json_path
        self.quiet = quiet
        self.episodes: list[dict[str, Any]] = []
        self.mode_wall: dict[str, float] = {}
        self.mode_started: dict[str, float] = {}
        self.partial = False
        self.started = time.time()
        #: env index -> the job it is running (to account for an env process that died)
        self.current: dict[int, tuple[str, int, int]] = {}
        self._last_write = -1e9

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def report(self) -> dict[str, Any]:
        modes = {}
        for m in self.s.modes:
            if m not in self.mode_started:
                continue
            wall = self.mode_wall.get(m, time.perf_counter() - self.mode_started[m])
            modes[m] = summarize_mode(m, [e for e in self.episodes if e["mode"] == m], self.tasks, wall)
        info = self.info
        model = {
            k: getattr(info, k)
            for k in ("model_type", "cameras", "state_dim", "action_dim", "horizon", "default_steps", "image_size", "critic_loaded", "calibration_loaded", "max_candidates")
        }
        model["cameras"] = list(model["cameras"])
        model["default_clutch"] = asdict(info.default_clutch)
        return {
            "kind": "vla-attc-eval-libero",
            "version": 1,
            "suite": self.s.suite,
            "target": self.s.target,
            "partial": self.partial,
            "started_unix": self.started,
            "elapsed_s": time.time() - self.started,
            "settings": self.s.public(),
            "model": model,
            "tasks": self.tasks,
            "success_rate": suite_summary(modes),
            "modes": modes,
            "episodes": self.episodes,
        }

    def write_json(self, force: bool = True) -> None:
        """Writes the report (atomically). ``force=False`` (after an episode) writes at most
        every 10 s: a long run's report is megabytes."""
        if not self.json_path:
            return
        now = time.perf_counter()
        if not force and now - self._last_write < 10.0:
            return
        self._last_write = now
        p = Path(self.json_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.report(), indent=1, default=_json_default))
        os.replace(tmp, p)

    def run(self) -> int:
        ctx = mp.get_context("spawn")
        jobs = ctx.Queue()
        results = ctx.Queue()
        stop = ctx.Event()
        counters = [ctx.Value("q", 0, lock=False) for _ in range(self.s.envs)]
        procs = [
            ctx.Process(target=worker_main, args=(i, self.s, self.s.cameras, jobs, results, stop, counters[i]), daemon=True, name=f"libero-env-{i}")
            for i in range(self.s.envs)
        ]
        for p in procs:
            p.start()
        interrupted = False
        fatal = False
        exited = 0
        try:
            for mode in self.s.modes:
                if interrupted or fatal:
                    break
                todo = [(mode, t, e) for t in self.s.tasks for e in range(self.s.episodes)]
                self.mode_started[mode] = time.perf_counter()
                self.log(f"== {mode.upper()}: {len(todo)} episode(s) on {self.s.envs} env(s)")
                self.write_json()  # from the start: a report exists even before the first episode ends
                for j in todo:
                    jobs.put(j)
                pending = len(todo)
                done_here = 0
                last_beat = time.perf_counter()
                steps_at_start = sum(c.value for c in counters)
                while pending > 0:
                    try:
                        kind, idx, payload = results.get(timeout=1.0)
                    except queue.Empty:
                        if time.perf_counter() - last_beat >= 15.0:
                            last_beat = time.perf_counter()
                            el = last_beat - self.mode_started[mode]
                            st = sum(c.value for c in counters) - steps_at_start
                            self.log(f"[{mode}] {done_here}/{len(todo)} episodes done, {st} env steps in {el:.0f} s ({st / max(el, 1e-9):.1f} actions/s)")
                        for i, p in enumerate(procs):
                            if not p.is_alive() and i in self.current:
                                m, t, e = self.current.pop(i)
                                rec = _empty_record({"mode": m, "task_id": t, "episode": e, "worker": i, "error": f"env process {i} died (exit code {p.exitcode})"})
                                self.episodes.append(rec)
                                pending -= 1
                                done_here += 1
                                fatal = True
                                self.log(self._episode_line(mode, done_here, len(todo), rec))
                        if not any(p.is_alive() for p in procs):
                            self.log("all env processes exited")
                            fatal = True
                            break
                        continue
                    if kind == "start":
                        self.current[idx] = payload
                        continue
                    if kind == "fatal":
                        self.log(f"env {idx} failed to start: {payload}")
                        fatal = True
                        exited += 1
                        if exited >= len(procs):
                            break
                        continue
                    if kind == "exit":
                        exited += 1
                        continue
                    pending -= 1
                    if kind == "skipped":
                        continue
                    self.current.pop(idx, None)
                    rec = _empty_record(payload)
                    self.episodes.append(rec)
                    done_here += 1
                    self.log(self._episode_line(mode, done_here, len(todo), rec))
                    self.write_json(force=False)
                self.mode_wall[mode] = time.perf_counter() - self.mode_started[mode]
                self.write_json()
        except KeyboardInterrupt:
            interrupted = True
            self.partial = True
            stop.set()
            self.log("interrupted: stopping the episodes in flight (Ctrl-C again to stop at once)")
            try:
                self._drain(results, procs, jobs)
            except KeyboardInterrupt:
                for p in procs:
                    if p.is_alive():
                        p.terminate()
            for m in self.mode_started:
                self.mode_wall.setdefault(m, time.perf_counter() - self.mode_started[m])
        finally:
            for _ in procs:
                jobs.put(None)
            for p in procs:
                p.join(timeout=10)
                if p.is_alive():
                    p.terminate()
        if fatal:
            self.partial = True
        self.write_json()
        rep = self.report()
        print(format_table(rep), flush=True)
        if self.json_path:
            self.log(f"report: {self.json_path}")
        if interrupted:
            return 130
        errors = sum(r["errors"] for r in rep["modes"].values())
        return 1 if (errors or fatal) else 0

    def _drain(self, results: Any, procs: list[Any], jobs: Any) -> None:
        """After a Ctrl-C: the envs finish their step in flight, skip the jobs left and exit;
        collect the episodes they report (interrupted ones too)."""
        for _ in procs:
            jobs.put(None)
        deadline = time.perf_counter() + 120
        while time.perf_counter() < deadline:
            try:
                kind, idx, payload = results.get(timeout=0.5)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    return
                continue
            if kind == "episode":
                self.episodes.append(_empty_record(payload))
                self.current.pop(idx, None)

    def _episode_line(self, mode: str, n: int, total: int, rec: dict[str, Any]) -> str:
        el = time.perf_counter() - self.mode_started[mode]
        eta = el / n * (total - n) if n else 0.0
        if rec.get("error"):
            outcome = f"ERROR {rec['error']}"
        elif rec.get("interrupted"):
            outcome = f"interrupted at step {rec['steps']}"
        elif rec["success"]:
            outcome = f"success at step {rec['steps']}"
        else:
            outcome = f"fail ({rec['steps']} steps)"
        calls = rec["policy_calls"]
        hz = _rate(rec["steps"], rec["loop_s"])
        delib = _rate(rec["deliberations"], calls)
        done = [e for e in self.episodes if e["mode"] == mode and not e.get("error") and not e.get("interrupted")]
        sr = _rate(sum(1 for e in done if e["success"]), len(done))
        return (
            f"[{mode} {n}/{total}] task {rec['task_id']} ep {rec['episode']}: {outcome} | {calls} calls, "
            f"delib {_pct(delib)}, {_num(hz, '{:.1f}')} actions/s | success so far {_pct(sr)} | eta {eta / 60:.1f} min"
        )


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")


# -- command line ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m vla_attc_client.eval_libero",
        description="LIBERO closed loop against vla-attc serve: success rate per task and suite for each clutch mode.",
    )
    p.add_argument("--target", required=True, help="HOST:PORT of vla-attc serve (gRPC)")
    p.add_argument("--token", default=os.environ.get("VLA_ATTC_TOKEN"), help="bearer token (default $VLA_ATTC_TOKEN)")
    p.add_argument("--tls-ca", help="PEM of the CA that signed the server's certificate (turns TLS on)")
    p.add_argument("--tls-server-name", help="name to check the server certificate against")
    p.add_argument("--suite", default="libero_10", help="libero_10 (LIBERO-LONG), libero_spatial, libero_object, libero_goal, libero_90")
    p.add_argument("--tasks", help="task ids of the suite, e.g. 0,3,5-7 (default: all)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per task and mode (init states 0..N-1; default 50)")
    p.add_argument("--first-init-state", type=int, default=0, help="init state of episode 0 (default 0)")
    p.add_argument("--envs", type=int, default=4, help="LIBERO envs at once, one process and one connection each (default 4)")
    p.add_argument("--max-steps", type=int, help="actions per episode (default: LeRobot's for the suite, libero_10: 520)")
    p.add_argument("--modes", default="never,auto,always", help="clutch modes, run one after the other (default never,auto,always)")
    p.add_argument("--replan-every", type=int, default=5, help="actions executed from each chunk before asking again (LeRobot's n_action_steps; default 5, as openpi's LIBERO example)")
    p.add_argument("--seed", type=int, default=7, help="seeds the env resets and every Act's noise (the same in every mode)")
    p.add_argument("--num-candidates", type=int, help="candidates when deliberating (default: the server's)")
    p.add_argument("--threshold", type=float, help="AUTO's uncertainty threshold (default: the server's)")
    p.add_argument("--percentile", type=float, help="AUTO's threshold as a percentile of the server's calibration")
    p.add_argument("--num-steps", type=int, help="flow-matching steps (default: the model's)")
    p.add_argument("--selector", choices=["default", "critic", "medoid"], help="how a deliberation picks (default: the server's)")
    p.add_argument("--camera", action="append", default=[], metavar="LIBERO=MODEL", help="map LeRobot's LIBERO camera (image = agentview, image2 = wrist) to a model camera, e.g. image=base_0_rgb (default: same names, else by position)")
    p.add_argument("--image-size", type=int, default=256, help="render size, square (default 256, LeRobot's LIBERO datasets)")
    p.add_argument("--soft-reset", action="store_true", help="LeRobot's opt-in soft reset (no model/renderer rebuild per episode: faster, observations may differ slightly)")
    p.add_argument("--timeout", type=float, default=60.0, help="deadline of one Act, seconds (default 60)")
    p.add_argument("--json", dest="json_path", metavar="FILE", help="write the report as JSON (rewritten as episodes end, at most every 10 s, and at the end)")
    p.add_argument("--video", dest="video_dir", metavar="DIR", help="write an MP4 per episode under DIR/<mode>/ with the clutch's decisions drawn in")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    from . import libero_env as le

    try:
        le.prepare_runtime()  # MUJOCO_GL=egl etc. before anything imports libero; inherited by the envs
    except RuntimeError as e:
        print(f"eval_libero: {e}", file=sys.stderr)
        return 2
    modes = [m.strip().lower() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        print(f"eval_libero: unknown mode(s) {bad} (expected never, auto, always)", file=sys.stderr)
        return 2
    for name in ("episodes", "envs", "replan_every", "image_size"):
        if getattr(args, name) < 1:
            print(f"eval_libero: --{name.replace('_', '-')} must be >= 1", file=sys.stderr)
            return 2
    if args.video_dir:
        from .libero_video import check_video_support

        try:
            check_video_support()
        except RuntimeError as e:
            print(f"eval_libero: {e}", file=sys.stderr)
            return 2
    overrides = {}
    for c in args.camera:
        if "=" not in c:
            print(f"eval_libero: --camera wants LIBERO=MODEL, got '{c}'", file=sys.stderr)
            return 2
        k, v = c.split("=", 1)
        overrides[k.strip()] = v.strip()

    from .client import PolicyClient

    client = PolicyClient(args.target, token=args.token, tls_ca=args.tls_ca, tls_server_name=args.tls_server_name)
    try:
        client.wait_ready(timeout=min(args.timeout, 30.0))
        info = client.info(timeout=10.0)
    except Exception as e:  # noqa: BLE001
        print(f"eval_libero: cannot reach the server at {args.target}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    finally:
        client.close()
    try:
        cameras = le.camera_mapping(info.cameras, overrides)
    except ValueError as e:
        print(f"eval_libero: {e}", file=sys.stderr)
        return 2
    problems = []
    if info.state_dim != le.STATE_DIM:
        problems.append(f"state_dim {info.state_dim} (LIBERO's is {le.STATE_DIM})")
    if info.action_dim < le.ACTION_DIM:
        problems.append(f"action_dim {info.action_dim} (LIBERO needs {le.ACTION_DIM})")
    if problems:
        print(f"eval_libero: the served model does not fit LIBERO: {', '.join(problems)}", file=sys.stderr)
        return 2
    if info.action_dim > le.ACTION_DIM:
        print(f"eval_libero: the model's action_dim is {info.action_dim}; LIBERO takes the first {le.ACTION_DIM}", file=sys.stderr)
    if args.replan_every > info.horizon:
        print(f"eval_libero: --replan-every {args.replan_every} > the model's horizon {info.horizon}; using {info.horizon}", file=sys.stderr)
        args.replan_every = info.horizon

    try:
        suite_tasks = le.suite_tasks(args.suite)
        task_ids = parse_tasks(args.tasks, len(suite_tasks))
    except ValueError as e:
        print(f"eval_libero: {e}", file=sys.stderr)
        return 2
    tasks = [{"task_id": i, "name": n, "language": lang} for i, n, lang in suite_tasks if i in task_ids]
    settings = Settings(
        target=args.target,
        suite=args.suite,
        tasks=task_ids,
        episodes=args.episodes,
        envs=min(args.envs, len(task_ids) * args.episodes),
        max_steps=args.max_steps or le.suite_max_steps(args.suite),
        modes=modes,
        replan_every=args.replan_every,
        seed=args.seed,
        image_size=args.image_size,
        hard_reset=not args.soft_reset,
        num_candidates=args.num_candidates,
        threshold=args.threshold,
        percentile=args.percentile,
        num_steps=args.num_steps,
        selector=args.selector,
        timeout=args.timeout,
        token=args.token,
        tls_ca=args.tls_ca,
        tls_server_name=args.tls_server_name,
        cameras=cameras,
        video_dir=args.video_dir,
        first_init_state=args.first_init_state,
    )
    print(
        f"eval_libero: {info.model_type} at {args.target} (cameras {', '.join(info.cameras)}; "
        f"LIBERO {', '.join(f'{k}->{v}' for k, v in cameras.items())}; horizon {info.horizon}, "
        f"critic {'yes' if info.critic_loaded else 'no'}, calibration {'yes' if info.calibration_loaded else 'no'})",
        file=sys.stderr,
    )
    run = Run(settings, info, tasks, args.json_path, quiet=args.quiet)
    prev_term = signal.getsignal(signal.SIGTERM)

    def _term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    try:
        return run.run()
    finally:
        signal.signal(signal.SIGTERM, prev_term)


if __name__ == "__main__":
    sys.exit(main())
