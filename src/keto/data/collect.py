"""Collecting episodes into a dataset folder, resumably, with worker processes or Ray.

Episode seeds identify episodes. A collection asks for seeds ``S .. S+N-1``; the collector reads
the parts already stored, runs only the missing seeds and writes each finished episode at once
(see :mod:`keto.data.store` for why a SIGKILL loses at most the episodes in flight). The tool of
seed ``s`` is tool ``(s - origin) mod len(tools)``, where ``origin`` is the ``--seed`` of the
dataset's first collection (kept in ``dataset.json``), so a fresh collection stores exactly the
episodes ``keto evaluate`` with the same arguments runs, and a seed's record never depends on
which run collected it.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from keto import __version__
from keto.data.schema import FILL, Schema
from keto.data.store import (
    LOCK_NAME,
    META_NAME,
    SHARDS_DIR,
    DirLock,
    fsync_dir,
    meta_schema,
    new_meta,
    next_part_seq,
    part_name,
    read_meta,
    repair,
    scan,
    shard_name,
    warn,
    write_index,
    write_json_atomic,
    write_part,
)
from keto.errors import KetoError
from keto.evaluation import EvalConfig

BACKENDS = ("process", "ray")
#: metadata that must match for a collection to add to an existing dataset
IDENTITY = ("task", "policy", "policy_version", "tools", "tool_names", "layout")


@dataclass(frozen=True)
class CollectConfig(EvalConfig):
    """What to collect, and where: the episodes of a ``keto evaluate`` run (every
    :class:`~keto.evaluation.EvalConfig` field means the same here), stored in ``out``.

    Args:
        out: dataset folder (created if missing; an existing one is resumed).
        episodes: number of seeds to hold, ``seed .. seed + episodes - 1``.
        workers: worker processes (or Ray actors), each writing its own shard.
        backend: ``process`` (this machine) or ``ray``.
        address: Ray cluster address; None starts a local Ray instance.
        part_size: a worker merges its single-episode parts into one part every this many episodes.
    """

    out: Path = field(kw_only=True)
    backend: str = "process"
    address: str | None = None
    part_size: int = 32

    def eval_config(self, origin: int) -> EvalConfig:
        """The evaluation whose episode 0 is seed ``origin``."""
        return EvalConfig(**{**{f.name: getattr(self, f.name) for f in fields(EvalConfig)}, "seed": origin})


# ------------------------------------------------------------------------------------- checks

def _check_out(out: Path) -> bool:
    """KetoError unless ``out`` can hold a dataset; True if it already is one."""
    if out.exists():
        if not out.is_dir():
            raise KetoError(f"--out {out} exists and is not a folder")
        if not os.access(out, os.W_OK | os.X_OK):
            raise KetoError(f"--out {out} is not writable")
        if (out / META_NAME).exists():
            return True
        leftovers = [p for p in out.iterdir()  # what a collector killed before writing dataset.json leaves
                     if not (p.name == LOCK_NAME or (p.name == SHARDS_DIR and p.is_dir() and not any(p.iterdir())))]
        if leftovers:
            raise KetoError(f"--out {out} holds other files and no {META_NAME}: not a keto dataset "
                            "(give an empty or new folder)")
        return False
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise KetoError(f"--out {out}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise KetoError(f"--out {out}: {parent} is not writable")
    return False


def _check_config(cfg: CollectConfig) -> None:
    """The checks that need no tool loading."""
    cfg.eval_config(cfg.seed).validate()
    if cfg.backend not in BACKENDS:
        raise KetoError(f"unknown backend {cfg.backend!r} (expected one of {', '.join(BACKENDS)})")
    if cfg.part_size < 1:
        raise KetoError(f"--part-size must be at least 1, got {cfg.part_size}")
    if cfg.address is not None and cfg.backend != "ray":
        raise KetoError("--address is only for --backend ray")


def _identity(cfg: CollectConfig) -> dict[str, Any]:
    """Load the tools and policy (without starting a simulator) and describe what is collected."""
    from keto.methods import make_policy
    from keto.tools import resolve_tools

    tools = resolve_tools(cfg.tools)
    policy = make_policy(cfg.policy, cfg.task, cfg.checkpoint, cfg.explore)
    if policy.privileged and not all(t.labelled for t in tools):
        unlabelled = next(t.name for t in tools if not t.labelled)
        raise KetoError(f"the {cfg.policy} policy needs tools with labelled parts; {unlabelled!r} has none")
    return {"task": cfg.task, "policy": cfg.policy, "policy_version": str(policy.version), "tools": cfg.tools,
            "tool_names": [t.name for t in tools], "layout": cfg.layout}


def _describe(meta: dict[str, Any]) -> str:
    version = f" v{meta['policy_version']}" if "policy_version" in meta else ""
    return f"{meta['task']}/{meta['policy']}{version}/{meta['tools']} ({meta['layout']} layout)"


def _check_same(out: Path, meta: dict[str, Any], identity: dict[str, Any]) -> None:
    for key in IDENTITY:
        if key in identity and meta.get(key) != identity[key]:
            what = "tools in the spec" if key == "tool_names" else key.replace("_", " ")
            raise KetoError(f"{out} holds {_describe(meta)} episodes; refusing to mix in {_describe(identity)} "
                            f"(different {what}; use another --out)")


# ------------------------------------------------------------------------------------ writing

class ShardWriter:
    """The one writer of one shard folder: each episode becomes a part at once; every
    ``part_size`` episodes the single-episode parts are merged into one part (which names them
    in ``supersedes``) and deleted. Rows are :meth:`Schema.row` rows of ``schema``."""

    def __init__(self, shard_dir: Path, part_size: int, attrs: dict[str, Any], schema: Schema) -> None:
        self.dir = Path(shard_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        fsync_dir(self.dir.parent)
        self.lock = DirLock(self.dir, "keto collect writer", wait_s=60.0)
        self.lock.acquire()
        self.part_size = part_size
        self.attrs = dict(attrs, shard=self.dir.name)
        self.schema = schema
        self.seq = next_part_seq(self.dir)
        self.pending: list[tuple[str, dict[str, Any]]] = []

    def _next_name(self) -> str:
        name = part_name(self.seq)
        self.seq += 1
        return name

    def add(self, row: dict[str, Any]) -> None:
        name = self._next_name()
        write_part(self.dir / name, [row], self.attrs, self.schema)
        self.pending.append((name, row))
        if len(self.pending) >= self.part_size:
            self.merge()

    def merge(self) -> None:
        if len(self.pending) >= 2:
            names = [name for name, _ in self.pending]
            write_part(self.dir / self._next_name(), [row for _, row in self.pending],
                       dict(self.attrs, supersedes=names), self.schema)
            for name in names:
                try:
                    (self.dir / name).unlink()
                except FileNotFoundError:
                    pass
            fsync_dir(self.dir)
        self.pending = []

    def close(self) -> None:
        try:
            self.merge()
        finally:
            self.lock.release()


# ------------------------------------------------------------------------------- process backend

def _die_with_parent() -> None:
    """Linux: have the kernel kill this worker when the collector dies (even by SIGKILL)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _worker_main(worker: int, eval_config, origin: int, shard_dir: str, part_size: int, tasks, results,
                 parent: int) -> None:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the collector stops us on Ctrl-C
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    writer = None
    try:
        from keto.evaluation import Runner

        runner = Runner(eval_config)  # eval_config.seed is the dataset's origin seed
        schema = Schema.for_task(eval_config.task)
        attrs = {"task": eval_config.task, "policy": eval_config.policy, "policy_version": str(runner.policy.version),
                 "tools": eval_config.tools, "layout": eval_config.layout, "origin_seed": origin}
        results.put(("ready", worker))
        while True:
            seed = tasks.get()
            if seed is None or os.getppid() != parent:
                break
            if writer is None:  # only once the collector holds the dataset's lock and has read it
                writer = ShardWriter(Path(shard_dir), part_size, attrs, schema)
            record = runner.episode(seed - origin, keep_data=True)
            writer.add(schema.row(record, eval_config.task))
            results.put(("done", worker, seed, record["success"], record["grasped"], record["failure"]))
        if writer is not None:
            writer.close()
            writer = None
        results.put(("exit", worker))
    except KetoError as err:
        results.put(("error", worker, str(err)))
    except Exception as err:
        results.put(("error", worker, f"worker {worker}: {type(err).__name__}: {err}".splitlines()[0]))
    finally:
        if writer is not None:
            writer.lock.release()


class _ProcessPool:
    """Worker processes (spawn), each with its own Runner and its own shard ``shard-<w>``.

    They are started before the collector reads the dataset, so their start-up (imports, tool
    loading, simulator) overlaps the collector's own checks; they write nothing until the first
    seed arrives, which is after the collector holds the dataset's lock."""

    def __init__(self, cfg: CollectConfig, origin: int, workers: int) -> None:
        self.ctx = mp.get_context("spawn")
        self.tasks = self.ctx.Queue()
        self.results = self.ctx.Queue()
        self.workers = workers
        shards = Path(cfg.out) / SHARDS_DIR
        self.procs = [self.ctx.Process(target=_worker_main, name=f"keto-collect-{w}", daemon=True,
                                       args=(w, cfg.eval_config(origin), origin, str(shards / shard_name(w)),
                                             cfg.part_size, self.tasks, self.results, os.getpid()))
                      for w in range(workers)]
        for proc in self.procs:
            proc.start()

    def stop(self) -> None:
        for proc in self.procs:
            if proc.is_alive():
                proc.terminate()
        for proc in self.procs:
            proc.join(timeout=5)

    def run(self, missing: list[int], done, ready) -> None:
        """Collect ``missing`` (seeds); returns when every worker has exited."""
        for seed in missing:
            self.tasks.put(seed)
        for _ in range(self.workers):
            self.tasks.put(None)
        exited: set[int] = set()
        dead: set[int] = set()
        try:
            while len(exited | dead) < self.workers:
                try:
                    msg = self.results.get(timeout=0.5)
                except queue.Empty:
                    for w, proc in enumerate(self.procs):
                        if w not in exited and w not in dead and not proc.is_alive():
                            try:  # it may have sent messages just before dying: read them first
                                while True:
                                    _handle(self.results.get(timeout=0.2), exited, done, ready)
                            except queue.Empty:
                                pass
                            if w not in exited:
                                dead.add(w)
                                warn(f"worker {w} died (exit code {proc.exitcode}); its episode in flight is lost, "
                                     "rerun the same command to collect what is missing")
                    continue
                _handle(msg, exited, done, ready)
        except BaseException:
            self.stop()
            raise
        for proc in self.procs:
            proc.join(timeout=30)


def _handle(msg: tuple, exited: set[int], done, ready) -> None:
    kind = msg[0]
    if kind == "ready":
        ready(msg[1])
    elif kind == "done":
        done(msg[2], msg[3], msg[4], msg[5])
    elif kind == "exit":
        exited.add(msg[1])
    elif kind == "error":
        raise KetoError(msg[2])


# ----------------------------------------------------------------------------------- ray backend

class _EpisodeActor:
    """A Ray actor holding one Runner (the same episode function as the process workers)."""

    def __init__(self, eval_config, origin: int) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        self.origin = origin
        self.task = eval_config.task
        self.schema = Schema.for_task(self.task)
        self.error: str | None = None
        try:
            from keto.evaluation import Runner

            self.runner = Runner(eval_config)
        except KetoError as err:
            self.error = str(err)

    def episode(self, seed: int):
        if self.error is not None:
            return ("error", self.error)
        try:
            record = self.runner.episode(seed - self.origin, keep_data=True)
            return ("done", self.schema.row(record, self.task), record["failure"])
        except KetoError as err:
            return ("error", str(err))


def _import_ray():
    try:
        import ray
    except ImportError:
        raise KetoError("the ray backend needs ray, which is not installed (pip install 'keto[ray]')") from None
    return ray


def _check_ray_address(address: str | None) -> None:
    """A quick TCP check of ``host:port`` (or ``ray://host:port``): ray.init itself retries for minutes."""
    if address is None or address in ("auto", "local"):
        return
    import socket

    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise KetoError(f"--address {address!r}: expected host:port, ray://host:port, auto or local")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as err:
        raise KetoError(f"cannot reach Ray at {address}: {err.strerror or err}") from None


def _ray_backend(cfg: CollectConfig, origin: int, missing: list[int], attrs: dict[str, Any], done,
                 ready) -> None:
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        try:
            if cfg.address is None:
                ray.init(address="local", num_cpus=cfg.workers, include_dashboard=False,
                         log_to_driver=False, configure_logging=False)
            else:
                ray.init(address=cfg.address, log_to_driver=False, configure_logging=False)
        except Exception as err:
            where = cfg.address or "a local instance"
            raise KetoError(f"cannot start Ray ({where}): {type(err).__name__}: {err}".splitlines()[0]) from None
        started = True
    try:
        workers = min(cfg.workers, len(missing))
        actor_cls = ray.remote(num_cpus=1)(_EpisodeActor)
        eval_config = cfg.eval_config(origin)
        actors = [actor_cls.remote(eval_config, origin) for _ in range(workers)]
        # the driver is the only writer: one shard per actor, same format as the process workers
        shards = Path(cfg.out) / SHARDS_DIR
        schema = Schema.for_task(cfg.task)
        writers = [ShardWriter(shards / shard_name(w), cfg.part_size, attrs, schema) for w in range(workers)]
        todo = deque(missing)
        inflight: dict[Any, tuple[int, int]] = {}
        try:
            for a in range(workers):
                for _ in range(2):  # one running, one queued, per actor
                    if todo:
                        seed = todo.popleft()
                        inflight[actors[a].episode.remote(seed)] = (a, seed)
            while inflight:
                finished, _ = ray.wait(list(inflight), num_returns=1)
                a, seed = inflight.pop(finished[0])
                try:
                    result = ray.get(finished[0])
                except Exception as err:
                    raise KetoError(f"ray actor {a} failed on seed {seed}: {type(err).__name__}: {err}"
                                    .splitlines()[0]) from None
                if result[0] == "error":
                    raise KetoError(result[1])
                row = result[1]
                ready(a)  # an actor's first result: it has started
                writers[a].add(row)
                done(seed, row["success"], row["grasped"], result[2])
                if todo:
                    nxt = todo.popleft()
                    inflight[actors[a].episode.remote(nxt)] = (a, nxt)
        finally:
            for writer in writers:
                writer.close()
            for actor in actors:
                ray.kill(actor)
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------------------ collect

def collect(cfg: CollectConfig, progress: bool = True) -> dict[str, Any]:
    """Collect the missing episodes of ``cfg`` into ``cfg.out``; return a summary dict.

    ``wall_seconds`` counts from this call (so it includes the workers' start-up and the checks);
    ``steady_episodes_per_second`` is the rate once every worker had started."""
    start = time.perf_counter()
    out = Path(cfg.out)
    _check_config(cfg)
    exists = _check_out(out)
    meta = read_meta(out) if exists else None
    schema = Schema.for_task(cfg.task)
    if meta is not None:  # what can be compared before the tools are loaded, so a mismatch fails at once
        _check_same(out, meta, {k: getattr(cfg, k) for k in ("task", "policy", "tools", "layout")})
        stored = meta_schema(meta, out / META_NAME)
        if stored != schema:
            raise KetoError(f"{out} holds episodes measured as {stored.describe()}; this keto's {cfg.task} task "
                            f"measures {schema.describe()} (use another --out)")
    if cfg.backend == "ray":
        _import_ray()
        _check_ray_address(cfg.address)
    origin = int(meta["origin_seed"]) if meta is not None else cfg.seed
    pool = _ProcessPool(cfg, origin, min(cfg.workers, cfg.episodes)) if cfg.backend == "process" else None
    try:
        identity = _identity(cfg)
        if meta is not None:
            _check_same(out, meta, identity)
        try:
            out.mkdir(parents=True, exist_ok=True)
            (out / SHARDS_DIR).mkdir(exist_ok=True)
        except OSError as err:
            raise KetoError(f"--out {out}: cannot create it ({err.strerror or err})") from None
        with DirLock(out, "keto collect"):
            if meta is None:
                meta = new_meta(**identity, origin_seed=origin, keto_version=__version__, created=time.time(),
                                config={k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
                                fields=_field_doc(schema))
                write_json_atomic(out / META_NAME, meta)
            before = scan(out, schema, verify="all")
            repair(before)
            write_index(before)
            wanted = range(cfg.seed, cfg.seed + cfg.episodes)
            missing = [s for s in wanted if s not in before.location]
            attrs = {"task": cfg.task, "policy": cfg.policy, "policy_version": identity["policy_version"],
                     "tools": cfg.tools, "layout": cfg.layout, "origin_seed": origin}
            stats = {"collected": 0, "successes": 0, "grasped": 0}
            ready_at: dict[int, float] = {}
            done_at: list[float] = []
            bar = _progress(cfg, len(missing), progress)

            def ready(worker: int) -> None:
                ready_at.setdefault(worker, time.perf_counter())

            def done(seed: int, success: bool, grasped: bool, failure: str | None) -> None:
                done_at.append(time.perf_counter())
                stats["collected"] += 1
                stats["successes"] += bool(success)
                stats["grasped"] += bool(grasped)
                bar.update(1)
                bar.set_postfix(success=f"{stats['successes']}/{stats['collected']}")

            try:
                if pool is not None:
                    pool.run(missing, done, ready)  # with nothing missing the workers just exit
                    pool = None
                elif missing:
                    _ray_backend(cfg, origin, missing, attrs, done, ready)
            finally:
                bar.close()
                wall = time.perf_counter() - start
                after = scan(out, schema, verify="changed")
                write_index(after)
    finally:
        if pool is not None:
            pool.stop()
    held = sum(1 for s in wanted if s in after.location)
    steady = None  # episodes/s once every worker had started (start-up excluded)
    workers = min(cfg.workers, len(missing)) if missing else 0
    if workers and len(ready_at) >= workers:
        t0 = max(ready_at.values())
        later = [t for t in done_at if t > t0]
        if len(later) >= max(2, 2 * workers) and later[-1] > t0:
            steady = len(later) / (later[-1] - t0)
    info = {
        "out": str(out), "task": cfg.task, "policy": cfg.policy, "tools": cfg.tools, "backend": cfg.backend,
        "workers": workers,
        "requested": cfg.episodes, "already_stored": cfg.episodes - len(missing),
        "collected": stats["collected"], "missing": cfg.episodes - held,
        "new_successes": stats["successes"], "new_grasped": stats["grasped"],
        "wall_seconds": wall, "episodes_per_second": stats["collected"] / wall if wall > 0 and stats["collected"] else 0.0,
        "steady_episodes_per_second": steady, "dataset_episodes": len(after.location), "shards": len(after.shards),
        "parts": len(after.parts),
    }
    return info


def one_line(info: dict[str, Any]) -> str:
    """The summary line ``keto collect`` prints."""
    n = info["collected"]
    rate = f"{100 * info['new_successes'] / n:.1f}%" if n else "-"
    grasp = f"{100 * info['new_grasped'] / n:.1f}%" if n else "-"
    text = (f"{info['task']} / {info['policy']} / {info['tools']}: collected {n} new episodes "
            f"({info['already_stored']} already stored) in {info['wall_seconds']:.1f} s = "
            f"{info['episodes_per_second']:.2f} episodes/s"
            + (f" ({info['steady_episodes_per_second']:.2f}/s after start-up)" if info["steady_episodes_per_second"] else "")
            + f" with {info['workers']} {info['backend']} worker{'' if info['workers'] == 1 else 's'}; "
            f"success {rate}, grasp {grasp}; {info['out']} holds {info['dataset_episodes']} episodes in "
            f"{info['shards']} shards, {info['parts']} parts")
    if info["missing"]:
        text += f"; {info['missing']} requested episodes still missing (rerun to resume)"
    return text


def _field_doc(schema: Schema) -> dict[str, str]:
    return {
        "seed": "int64, the env seed; identifies the episode",
        "episode": "int64, seed - origin_seed; the tool is tool_names[episode mod len(tool_names)]",
        "points": "float32 (P, 3), the observed point cloud (world frame, metres)",
        "keypoints": "float64 (3, 3), rows grasp, function, effect point (NaN for non-keypoint policies)",
        "grasp": "float64 (4,), grasp x, y, z, yaw",
        "final_pose": "float64 (3,), x_T, y_T, theta_T",
        "action": "float64 (7,), grasp x, y, z, yaw, x_T, y_T, theta_T",
        "target": "float32 (3,), the task's target point", "receiver": "float32 (3,), the receiver point",
        "success": "bool", "grasped": "bool",
        "seconds": "float64, wall-clock time of the episode (varies between runs)",
        "tool": "str, tool name", "failure": "str, failure reason ('' for none)",
        "task": "str", "policy": "str", "policy_version": "str",
        **{m.name: f"{m.dtype}{' ' + str(m.shape) if m.shape else ''}, measured by the episode "
                   f"({FILL[m.dtype]!r} when not measured)" for m in schema.measurements},
    }


def _progress(cfg: CollectConfig, total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=f"collect {cfg.task}/{cfg.policy}", unit="ep", disable=not enabled or total == 0,
                dynamic_ncols=True, leave=False)


__all__ = ["BACKENDS", "CollectConfig", "ShardWriter", "collect", "one_line"]
