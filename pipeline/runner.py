"""The stage graph executor: cache keys, atomic entries, reuse, resume, the run-dir lock.

The runner alone decides what runs. A node is one stage invocation (per-epoch stages have one node per
epoch); its cache key hashes the stage name, its hand-kept VERSION, a digest of its code (the stage module
and every project module it imports, see codehash.py), its config slice, its upstream keys and any
external input (the dataset manifest). An entry is `RUN/cache/<stage>/<key>/`, complete only once its
`manifest.json` (file sizes and sha256) is written; it is built in `<key>.partial/` and renamed into place.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from schemas.errors import EXIT_LOCKED, PipelineError
from stages.io.atomic import fsync_dir

log = logging.getLogger("tfvpr")

MANIFEST = "manifest.json"


@dataclass
class Node:
    """One stage invocation. `main(conf, inputs, out, env) -> dict` writes its artifacts into `out`."""
    stage: str
    main: Callable[..., dict | None]
    version: int  # bumped by hand for a deliberate invalidation
    conf: dict[str, Any]
    deps: dict[str, str] = field(default_factory=dict)  # role -> upstream node id
    epoch: int | None = None
    external: Any = None  # hashed too: e.g. the dataset's input manifest
    resumable: bool = False  # keep `<key>.partial/` across a kill so the stage can resume inside it
    publish: dict[str, str] = field(default_factory=dict)  # entry subfolder ("" = all) -> RUN/<name>/
    unhashed: tuple[str, ...] = ()  # "section.key" of conf that only steer parallelism, not results
    code: str = ""  # digest of the stage's source and the project modules it imports

    def hashed_conf(self) -> dict[str, Any]:
        conf = {k: dict(v) if isinstance(v, dict) else v for k, v in self.conf.items()}
        for dotted in self.unhashed:
            section, key = dotted.split(".", 1)
            conf.get(section, {}).pop(key, None)
        return conf

    @property
    def id(self) -> str:
        return f"{self.stage}@{self.epoch}" if self.epoch is not None else self.stage


def _json_default(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not hashable into a cache key: {type(value).__name__}")


def compute_keys(nodes: list[Node]) -> dict[str, str]:
    """Node id -> cache key, in graph order (upstream nodes come first in `nodes`)."""
    keys: dict[str, str] = {}
    for node in nodes:
        missing = [dep for dep in node.deps.values() if dep not in keys]
        if missing:
            raise RuntimeError(f"{node.id}: upstream {missing} not planned before it")
        payload = {"stage": node.stage, "version": node.version, "code": node.code, "epoch": node.epoch,
                   "conf": node.hashed_conf(),
                   "upstream": {role: keys[dep] for role, dep in sorted(node.deps.items())},
                   "external": node.external}
        text = json.dumps(payload, sort_keys=True, default=_json_default)
        keys[node.id] = hashlib.sha256(text.encode()).hexdigest()[:20]
    return keys


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as handle:
        json.dump(data, handle, indent=2, sort_keys=True, default=_json_default)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def entry_problem(entry: Path) -> str | None:
    """Why an entry can't be reused (None when it is complete and intact)."""
    manifest_path = entry / MANIFEST
    if not manifest_path.is_file():
        return "no manifest (incomplete)"
    try:
        manifest = json.loads(manifest_path.read_text())
        files = manifest["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return "unreadable manifest"
    for rel, meta in files.items():
        path = entry / rel
        try:
            size = path.stat().st_size
        except OSError:
            return f"missing file {rel}"
        if size != meta["size"]:
            return f"truncated or altered file {rel}"
        if file_sha256(path) != meta["sha256"]:
            return f"altered file {rel} (checksum)"
    return None


def read_manifest(entry: Path) -> dict:
    return json.loads((entry / MANIFEST).read_text())


def _finalise(partial: Path, final: Path, node: Node, key: str, summary: dict, seconds: float) -> None:
    files = {}
    # a kill between writing the manifest and the rename leaves one (or its .tmp) in a resumable partial:
    # it is rewritten below and must not list itself
    stale = {partial / MANIFEST, partial / (MANIFEST + ".tmp")}
    for path in sorted(p for p in partial.rglob("*") if p.is_file() and p not in stale):
        with open(path, "rb") as handle:
            os.fsync(handle.fileno())
        rel = path.relative_to(partial).as_posix()
        files[rel] = {"size": path.stat().st_size, "sha256": file_sha256(path)}
    manifest = {"node": node.id, "stage": node.stage, "epoch": node.epoch, "key": key,
                "version": node.version, "code": node.code, "conf": node.conf, "seconds": round(seconds, 3),
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "summary": summary or {}, "files": files}
    write_json_atomic(partial / MANIFEST, manifest)  # last: marks the entry complete
    fsync_dir(partial)
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)
    fsync_dir(final.parent)


def publish_entry(entry: Path, target: Path) -> None:
    """Expose a cache entry as a plain folder (RUN/export ...): hard links, swapped in atomically."""
    stamp = target / ".entry"
    sources = [p for p in entry.rglob("*") if p.is_file()]
    if stamp.is_file() and stamp.read_text() == str(entry.resolve()) and all(
            (target / p.relative_to(entry)).is_file()
            and (target / p.relative_to(entry)).stat().st_size == p.stat().st_size for p in sources):
        return
    staging = target.with_name(f".{target.name}.staging")
    if staging.exists():
        shutil.rmtree(staging)
    for path in entry.rglob("*"):
        dest = staging / path.relative_to(entry)
        if path.is_dir():
            dest.mkdir(parents=True, exist_ok=True)
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(path, dest)
        except OSError:
            shutil.copy2(path, dest)
    (staging / ".entry").write_text(str(entry.resolve()))
    old = target.with_name(f".{target.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if target.exists():
        os.replace(target, old)
    os.replace(staging, target)
    if old.exists():
        shutil.rmtree(old)


class RunLock:
    """RUN/lock holds the owner's pid; a live owner keeps others out (exit 3), a dead one is taken over."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / "lock"
        self.held = False

    def _owner_alive(self) -> tuple[bool, str]:
        try:
            info = json.loads(self.path.read_text())
            pid, host = int(info["pid"]), str(info.get("host", ""))
        except (OSError, ValueError, KeyError, TypeError):
            return False, "unreadable"
        if host and host != socket.gethostname():
            return True, f"pid {pid} on {host}"
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False, f"pid {pid}"
        except PermissionError:
            return True, f"pid {pid}"
        return True, f"pid {pid}"

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                alive, who = self._owner_alive()
                if alive:
                    raise PipelineError(f"another run ({who}) is using this run directory; wait for it or "
                                        f"choose another --out", where=self.path.parent,
                                        exit_code=EXIT_LOCKED) from None
                log.warning("taking over a stale lock left by %s", who)
                self.path.unlink(missing_ok=True)
                continue
            try:
                with os.fdopen(fd, "w") as handle:
                    json.dump({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}, handle)
            except OSError as exc:  # disk full: leave no empty lock behind
                self.path.unlink(missing_ok=True)
                raise PipelineError(f"cannot write the run lock: {exc.strerror or exc}", where=self.path) from None
            self.held = True
            return
        raise PipelineError("could not take the run lock", where=self.path, exit_code=EXIT_LOCKED)

    def release(self) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self) -> "RunLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def downstream_of(nodes: list[Node], stages: set[str]) -> set[str]:
    """Ids of nodes of the given stages and of everything that depends on them."""
    hit: set[str] = set()
    for node in nodes:
        if node.stage in stages or any(dep in hit for dep in node.deps.values()):
            hit.add(node.id)
    return hit


class Runner:
    def __init__(self, run_dir: Path, nodes: list[Node], make_env: Callable[[Node], Any]):
        self.run_dir = run_dir
        self.cache = run_dir / "cache"
        self.nodes = nodes
        self.make_env = make_env
        self.keys = compute_keys(nodes)

    def entry(self, node: Node) -> Path:
        return self.cache / node.stage / self.keys[node.id]

    def status(self) -> list[tuple[str, str, str]]:
        """(node id, done | stale | missing, key) for every planned node."""
        rows = []
        for node in self.nodes:
            entry = self.entry(node)
            if entry_problem(entry) is None:
                state = "done"
            else:
                state = "missing"
                for other in (self.cache / node.stage).glob("*/" + MANIFEST):
                    try:
                        if json.loads(other.read_text()).get("node") == node.id:
                            state = "stale"
                            break
                    except (OSError, ValueError):
                        continue
            rows.append((node.id, state, self.keys[node.id]))
        return rows

    def run(self, force: set[str] | None = None) -> dict[str, Path]:
        force = force or set()
        unknown = force - {n.stage for n in self.nodes}
        if unknown:
            raise PipelineError(f"--force names no planned stage: {', '.join(sorted(unknown))} "
                                f"(planned: {', '.join(dict.fromkeys(n.stage for n in self.nodes))})",
                                where="--force")
        forced = downstream_of(self.nodes, force)
        done: dict[str, Path] = {}
        for node in self.nodes:
            entry = self.entry(node)
            problem = entry_problem(entry)
            if node.id in forced and entry.exists():
                shutil.rmtree(entry)
                problem = "forced"
            if problem is None:
                log.info("%-10s reused   (%s)", node.id, self.keys[node.id][:10])
            else:
                if entry.exists() and problem != "forced":
                    log.warning("%-10s cache entry %s: %s; redoing it", node.id, entry.name[:10], problem)
                    shutil.rmtree(entry)
                self._execute(node, entry, done)
            done[node.id] = entry
            for sub, target in node.publish.items():
                try:
                    publish_entry(entry / sub if sub else entry, self.run_dir / target)
                except OSError as exc:  # the entry itself is complete; a rerun publishes it again
                    raise PipelineError(f"{node.id}: cannot publish {target}/: {exc.strerror or exc}",
                                        where=exc.filename or self.run_dir / target) from None
        return done

    def _execute(self, node: Node, entry: Path, done: dict[str, Path]) -> None:
        env = self.make_env(node)  # may refuse (e.g. no GPU for run.device = cuda) before anything is written
        partial = entry.with_name(entry.name + ".partial")
        if partial.exists() and not node.resumable:
            shutil.rmtree(partial)
        partial.mkdir(parents=True, exist_ok=True)
        inputs = {role: done[dep] for role, dep in node.deps.items()}
        start = time.perf_counter()
        try:
            summary = node.main(node.conf, inputs, partial, env) or {}
            seconds = time.perf_counter() - start
            _finalise(partial, entry, node, self.keys[node.id], summary, seconds)
        except OSError as exc:  # disk full, permissions ...: the entry stays incomplete, the cache consistent
            raise PipelineError(f"{node.id}: {exc.strerror or exc}", where=exc.filename or partial) from None
        log.info("%-10s ran in %.1f s", node.id, seconds)
