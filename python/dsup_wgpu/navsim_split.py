"""Planning a whole NAVSIM split in batches, outside NAVSIM's per-token loop: NAVSIM calls an
agent once per token, so the GPU waits between calls; here the frames of the split's logs are
decoded ahead on threads and planned ``batch`` per submit, and the trajectories written by token
for ``DsupWgpuAgent(trajectories=...)`` to hand to ``run_pdm_score``.

NAVSIM's logs (``navsim_logs/<split>/*.pkl``) are pickles of frame dicts; loading a pickle runs
whatever it holds, so only read logs from where NAVSIM's own data comes from.
"""

from __future__ import annotations

import collections
import concurrent.futures
import json
import os
import pathlib
import pickle
import time
from typing import Dict, Iterable, Iterator, List, Optional, Set, Tuple, Union

import numpy as np

from . import CAMERAS, InputError, Planner

PathLike = Union[str, os.PathLike]


def log_frames(logs_dir: PathLike, tokens: Optional[Set[str]] = None) -> Iterator[Dict]:
    """The frame dicts of every log under ``logs_dir`` (sorted by file name, frames in log
    order), only those whose ``token`` is in ``tokens`` when given."""
    for path in sorted(pathlib.Path(logs_dir).glob("*.pkl")):
        with open(path, "rb") as f:
            frames = pickle.load(f)
        for frame in frames:
            if tokens is None or frame["token"] in tokens:
                yield frame


def frame_inputs(frame: Dict, sensor_blobs: PathLike) -> Tuple[Dict[str, np.ndarray], Dict]:
    """A frame dict's three front cameras, decoded as NAVSIM decodes them
    (``np.array(PIL.Image.open(path))``), and its ego status, as the agent would see them."""
    from PIL import Image

    cams = {}
    for name in CAMERAS:
        entry = frame["cams"].get(name)
        if entry is None:
            raise InputError(f"token {frame['token']}: no {name} in the log")
        path = pathlib.Path(sensor_blobs) / entry["data_path"]
        cams[name] = np.array(Image.open(path))
    state = np.asarray(frame["ego_dynamic_state"], dtype=np.float64)
    status = {
        "driving_command": np.asarray(frame["driving_command"], dtype=np.float64),
        "velocity": state[:2],
        "acceleration": state[2:4],
    }
    return cams, status


def _planned_tokens(output: pathlib.Path) -> Set[str]:
    """The tokens planned in an earlier run's ``output``; a last line an interrupted run cut
    short is cut off the file first, so that the next record starts on a line of its own."""
    done = set()
    if not output.exists():
        return done
    data = output.read_bytes()
    whole = data[: data.rfind(b"\n") + 1]
    if len(whole) != len(data):
        with open(output, "r+b") as f:
            f.truncate(len(whole))
    for line in whole.splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and "trajectory" in record and "token" in record:
            done.add(record["token"])
    return done


def plan_split(
    logs_dir: PathLike,
    sensor_blobs: PathLike,
    output: PathLike,
    *,
    weights: Optional[PathLike],
    tokens: Optional[Iterable[str]] = None,
    batch: int = 4,
    jobs: Optional[int] = None,
    backend: str = "auto",
    precision: str = "f32",
    planner: Optional[Planner] = None,
) -> Dict[str, float]:
    """Plans the frames of ``logs_dir`` (every token, or ``tokens``) and appends one line per
    token to ``output``: ``{"token", "trajectory": [[x, y, heading] x 40]}``, or ``{"token",
    "error"}`` for a frame that cannot be planned. Tokens already planned in ``output`` are
    skipped (resumable). ``weights`` as :class:`Planner` takes them (``None`` is refused: pass
    ``"demo"`` for the demo model); ``planner`` reuses a loaded one. Returns the tokens planned
    and the tokens per second."""
    if weights is None and planner is None:
        raise InputError("plan_split needs weights: an exported checkpoint, or 'demo'")
    if planner is None:
        planner = Planner(
            None if os.fspath(weights) == "demo" else weights,
            batch=batch,
            backend=backend,
            precision=precision,
        )
    output = pathlib.Path(output)
    done = _planned_tokens(output)
    wanted = None if tokens is None else set(tokens)
    todo = [f for f in log_frames(logs_dir, wanted) if f["token"] not in done]
    start = time.perf_counter()
    count = 0
    step = planner.batch
    workers = jobs or os.cpu_count() or 2
    with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool, \
            open(output, "a", encoding="utf-8") as out:
        decoded = _decoded_ahead(pool, todo, sensor_blobs, window=2 * step + workers)
        pending: List[Tuple[str, object]] = []

        def flush():
            nonlocal count
            good = [(t, x) for t, x in pending if not isinstance(x, Exception)]
            by_token = {}
            try:
                plans = planner.plan_batch([x for _, x in good]) if good else []
                by_token = {t: p for (t, _), p in zip(good, plans)}
            except InputError:
                # One frame the planner refuses: the others planned one by one, it an error.
                for t, x in good:
                    try:
                        by_token[t] = planner.plan(*x)
                    except InputError as e:
                        by_token[t] = e
            for token, x in pending:
                x = by_token.get(token, x)
                if isinstance(x, Exception):
                    record = {"token": token, "error": str(x)}
                else:
                    record = {"token": token, "trajectory": x["trajectory"].tolist()}
                out.write(json.dumps(record) + "\n")
                count += 1
            out.flush()
            pending.clear()

        for frame, inputs in zip(todo, decoded):
            pending.append((frame["token"], inputs))
            if len(pending) == step:
                flush()
        if pending:
            flush()
    seconds = time.perf_counter() - start
    return {"tokens": count, "seconds": seconds, "tokens_per_s": count / seconds if seconds else 0.0}


def _decoded_ahead(pool, frames: List[Dict], sensor_blobs: PathLike, window: int) -> Iterator:
    """Each frame's decoded inputs, in order, with at most ``window`` decoded or decoding at once
    (a split's cameras would not fit in memory all together)."""
    futures = collections.deque()
    for frame in frames:
        futures.append(pool.submit(_decoded, frame, sensor_blobs))
        if len(futures) >= window:
            yield futures.popleft().result()
    while futures:
        yield futures.popleft().result()


def _decoded(frame: Dict, sensor_blobs: PathLike):
    try:
        return frame_inputs(frame, sensor_blobs)
    except Exception as e:  # a bad frame is its own error record, never the whole split's
        return e


def load_trajectories(path: PathLike) -> Dict[str, np.ndarray]:
    """The planned trajectories of a :func:`plan_split` output, by token ((40, 3) float32)."""
    plans = {}
    with open(path, "rb") as f:
        for n, line in enumerate(f, 1):
            try:
                record = json.loads(line)
            except ValueError:
                if not line.endswith(b"\n"):
                    break  # cut short by an interrupted run
                raise InputError(f"{path}: line {n} is not JSON") from None
            if isinstance(record, dict) and "trajectory" in record and "token" in record:
                poses = np.asarray(record["trajectory"], dtype=np.float32)
                if poses.ndim != 2 or poses.shape[1] != 3 or not np.isfinite(poses).all():
                    raise InputError(f"{path}: line {n}: a trajectory of (x, y, heading) poses")
                plans[record["token"]] = poses
    return plans
