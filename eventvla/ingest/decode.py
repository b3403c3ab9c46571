"""One log -> its episodes, validated and resampled onto the frame grid (runs in a worker process).

Usage:
    result = decode_log(Path("logs/pick_place/static/ep000001.mcap"), cfg)
    for ep in result.episodes: ep.frames["observation.state"]  # (T, 4) float32
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.episodes import CONDITIONS
from eventvla.ingest import messages as M
from eventvla.ingest.config import EventSpec, ImportConfig, vector_streams
from eventvla.ingest.errors import LogError
from eventvla.ingest.readers import RawMessage, read_log
from eventvla.ingest.resample import event_frames, hold, latency_stats, make_grid, ok_runs
from eventvla.keys import ACTION, ENV_STATE, STAMP_PREFIX, STATE, image_key

#: The dataset feature of each vector stream.
VECTOR_KEYS = {"state": STATE, "action": ACTION, "environment_state": ENV_STATE}


@dataclass
class Episode:
    """One resampled episode: LeRobot feature key -> per-frame array, plus what the sidecar needs."""

    source: str
    log_episode: int  # index within its log (pieces of a split episode share it; ``summary["piece"]``)
    task: str
    instruction: str
    condition: str
    frames: dict[str, np.ndarray]
    events: dict[str, list[tuple[int, str]]]
    summary: dict[str, Any]

    @property
    def num_frames(self) -> int:
        return len(self.frames[STATE])


@dataclass
class LogResult:
    """What a worker sends back for one log."""

    path: str
    episodes: list[Episode] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)  # bad episodes (skip_bad) or the whole log
    loss: dict | None = None
    names: dict[str, list[str]] = field(default_factory=dict)


def decode_log(path: Path, cfg: ImportConfig) -> LogResult:
    """Reads, splits, validates and resamples one log.

    Raises:
        LogError: the log (or, without ``skip_bad``, one of its episodes) is bad.
    """
    tm = cfg.topic_map
    streams = {**{name: c.topic for name, c in tm.cameras.items()},
               **{name: spec.topic for name, spec in vector_streams(tm).items()}}
    for name, topic in streams.items():
        if not topic:
            raise LogError(str(path), f"topic map {tm.name!r} gives no topic for stream {name!r}")
    extra = [e.topic for e in tm.events.values()] + [tm.episode.marker_topic, tm.episode.info_topic]
    log = read_log(path, set(streams.values()) | {t for t in extra if t})
    if not log.messages:
        has = sorted(log.topic_types) or "none"
        raise LogError(str(path), f"empty log: no messages on the mapped topics (topics in the log: {has})")
    by_topic: dict[str, list[RawMessage]] = {}
    for m in log.messages:
        by_topic.setdefault(m.topic, []).append(m)
    announced = _announced_topics(tm, by_topic) - set(by_topic)
    if announced:  # a distractor marker topic that an info message names: read it too
        for m in read_log(path, announced).messages:
            by_topic.setdefault(m.topic, []).append(m)
    for msgs in by_topic.values():
        msgs.sort(key=lambda m: m.log_time_ns)  # a linear MCAP scan yields chunk order, not time order
    if "environment_state" in streams and not by_topic.get(streams["environment_state"]):
        del streams["environment_state"]  # optional: a log without it imports without the feature
    for name, topic in streams.items():
        if not by_topic.get(topic):
            raise LogError(str(path), f"missing topic {topic} (stream {name!r} of topic map {tm.name!r}); "
                           f"topics in the log: {sorted(log.topic_types)}")
    _check_types(path, tm, streams, by_topic)

    result = LogResult(str(path), loss=log.loss)
    file_info = _file_info(path, cfg, log.metadata)
    for i, (start, end, marker_info) in enumerate(_windows(tm.episode.marker_topic, by_topic)):
        try:
            window = {t: [m for m in msgs if start <= m.log_time_ns < end] for t, msgs in by_topic.items()}
            result.episodes.extend(_episodes(path, i, cfg, streams, window, {**file_info, **marker_info},
                                             result.names))
        except LogError as err:
            if not cfg.skip_bad:
                raise
            result.skipped.append({"source": str(path), "episode": i, "reason": err.problem})
    return result


def _image_signature(path: Path, episode: int, topic: str, j: int, m: RawMessage) -> tuple:
    try:
        return M.image_signature(m.msg, m.msgtype)
    except ValueError as err:  # an encoding no camera stream can have (e.g. a damaged format string)
        raise LogError(str(path), f"topic {topic}: message {j}: {err}", episode) from err


def _check_types(path, tm, streams, by_topic) -> None:
    for name, topic in streams.items():
        msgtype = by_topic[topic][0].msgtype
        allowed = M.IMAGE_TYPES if name in tm.cameras else M.VECTOR_TYPES
        if msgtype not in allowed:
            raise LogError(str(path), f"topic {topic}: unknown message type {msgtype} for stream {name!r} "
                           f"(expected one of {allowed})")
    for topic in [e.topic for e in tm.events.values()] + [tm.episode.marker_topic, tm.episode.info_topic]:
        if topic and by_topic.get(topic) and by_topic[topic][0].msgtype not in M.STRING_TYPES:
            raise LogError(str(path), f"topic {topic}: unknown message type {by_topic[topic][0].msgtype} "
                           f"(expected std_msgs/msg/String holding JSON)")


#: The event stream that marks distractors (scene changes that need no reaction) instead of task
#: perturbations: a topic-map event of this name, or the topic an episode's info names as ``distractor_topic``
#: (the sim world's ``/sim/distractor``), goes to the sidecar's ``distractor_frames``.
DISTRACTOR_EVENT = "distractor"


def _announced_topics(tm, by_topic) -> set[str]:
    """The distractor marker topics that the info messages name (``distractor_topic``)."""
    topics = set()
    for topic in {tm.episode.info_topic, tm.episode.marker_topic} - {""}:
        for m in by_topic.get(topic, []):
            try:
                named = M.json_string(m.msg, m.msgtype).get("distractor_topic")
            except ValueError:
                continue
            if named:
                topics.add(str(named))
    return topics


def _event_specs(tm, info: dict[str, str]) -> dict[str, EventSpec]:
    """The topic map's event streams, plus the distractor markers of an episode whose info names their topic."""
    specs = dict(tm.events)
    if info.get("distractor_topic") and DISTRACTOR_EVENT not in specs:
        specs[DISTRACTOR_EVENT] = EventSpec(topic=info["distractor_topic"])
    return specs


def _windows(marker_topic: str, by_topic) -> list[tuple[int, int, dict]]:
    """Episode windows in log time: one per marker message, or the whole log."""
    markers = by_topic.get(marker_topic, []) if marker_topic else []
    if not markers:
        return [(-(2**63), 2**63, {})]
    times = [m.log_time_ns for m in markers] + [2**63]
    infos = []
    for m in markers:
        try:
            infos.append({k: str(v) for k, v in M.json_string(m.msg, m.msgtype).items()})
        except ValueError:
            infos.append({})
    return [(times[i], times[i + 1], infos[i]) for i in range(len(markers))]


def _file_info(path: Path, cfg: ImportConfig, metadata: dict) -> dict[str, str]:
    spec = cfg.topic_map.episode
    info = dict(spec.defaults)
    if spec.filename_pattern:
        match = re.search(spec.filename_pattern, str(path))
        if match:
            info.update({k: v for k, v in match.groupdict().items() if v})
    if spec.metadata_name and spec.metadata_name in metadata:
        info.update(metadata[spec.metadata_name])
    return info


def task_from_instruction(instruction: str) -> str:
    """The task name an episode gets when no source names one: its instruction as a lower-case
    identifier ("Pick up the cup." -> ``pick_up_the_cup``), so episodes with one instruction share a task."""
    return re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")[:64] or "task"


def _stamps(path, i, topic, msgs, reorder_s: float) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Header stamps (integer ns, exact), log time where a stamp is zero, in stamp order.

    Returns ``(stamps_ns, order, zero_count, reordered_count)``; stamps that step back by at most
    ``reorder_s`` (jitter of a fast stream) are sorted, a larger step back is an error.
    """
    header = np.array([M.header_stamp_ns(m.msg) for m in msgs], np.int64)
    log_ns = np.array([m.log_time_ns for m in msgs], np.int64)
    zero = header == 0
    stamps = np.where(zero, log_ns, header)
    running_max = np.maximum.accumulate(stamps)
    back = np.flatnonzero(running_max - stamps > round(reorder_s * 1e9))
    if len(back):
        j = int(back[0])
        raise LogError(str(path), f"topic {topic}: stamps go backwards at message {j} ({stamps[j] * 1e-9:.6f} s "
                       f"after {running_max[j] * 1e-9:.6f} s; more than topic_map.stamp_reorder_s={reorder_s})", i)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], order, int(zero.sum()), int((stamps < running_max).sum())


def _episodes(path, i, cfg: ImportConfig, streams, window, info, names_out) -> list[Episode]:
    """One log episode -> its LeRobot episodes (several when ``on_gap=split`` cuts it at gaps)."""
    tm = cfg.topic_map
    info = _episode_info(path, i, cfg, window, info)
    stamps, stamps_ns, samples, zero_stamps, reordered = _read_streams(path, i, tm, streams, window, names_out)

    grid = make_grid(stamps, tm.fps, tm.grid_phase)
    if len(grid) == 0:
        raise LogError(str(path), "streams do not overlap in time (no frame where every stream has started)", i)
    held, ok, missing = {}, {}, {}
    # cameras first: with state_at=camera the state is sampled at the reference camera's image stamps
    for name in sorted(streams, key=lambda n: n not in tm.cameras):
        spec = tm.cameras.get(name) or vector_streams(tm)[name]
        at = grid
        if name == "state" and tm.state_at == "camera" and tm.cameras:
            ref = next(iter(tm.cameras))
            at = np.where(held[ref][1] < np.inf, stamps[ref][held[ref][0]], grid)  # before the first image: grid
        index, ok[name], age = hold(stamps[name], at, spec.max_age_s)
        held[name] = (index, age)
        missing[name] = int((~ok[name]).sum())
    ok_all = np.logical_and.reduce(list(ok.values()))
    if cfg.on_missing == "reject" and not ok_all.all():
        worst = {k: v for k, v in missing.items() if v}
        raise LogError(str(path), f"{int((~ok_all).sum())} of {len(grid)} frames miss a stream beyond its max "
                       f"age (per stream: {worst}); on_missing=reject", i)
    spans = _spans(path, i, cfg, grid, ok, ok_all)

    # Events go to the first kept frame at or after them (rule 4), over the whole log episode; then
    # each is assigned to the piece holding that frame.
    kept = np.concatenate([np.arange(a, b) for a, b in spans])
    starts = np.cumsum([0] + [b - a for a, b in spans])
    event_at = _event_frames(tm, info, window, grid[kept])

    pieces, prev_end = [], 0
    for p_index, (a, b) in enumerate(spans):
        keep = np.arange(a, b)
        origin_ns = int(round(float(grid[a]) * 1e9))  # the piece's frame 0: stamps are relative to it
        frames: dict[str, np.ndarray] = {}
        for name in streams:
            index = held[name][0][keep]
            if name in tm.cameras:
                size = tuple(tm.cameras[name].image_size or tm.image_size)
                frames[image_key(name)] = _images(path, i, streams[name], samples[name], index, size)
            else:
                frames[VECTOR_KEYS[name]] = samples[name][index].astype(np.float32)
            frames[STAMP_PREFIX + name] = ((stamps_ns[name][index] - origin_ns) * 1e-9).reshape(-1, 1)
        if cfg.on_gap == "keep":
            frames["valid"] = ok_all[keep].astype(np.int8).reshape(-1, 1)
        events, lost_events = {}, {}
        for ename, (at, kinds) in event_at.items():
            local = at - starts[p_index]
            mine = (at >= 0) & (local >= 0) & (local < b - a)
            column = np.zeros((b - a, 1), np.int8)
            column[local[mine], 0] = 1
            if ename in tm.events:  # (an info-named distractor topic has no column: the sidecar holds it)
                frames[f"event.{ename}"] = column
            events[ename] = [(int(f), k) for f, k, m in zip(local, kinds, mine, strict=True) if m]
            if p_index == len(spans) - 1:
                lost_events[ename] = int((at < 0).sum())
        last = p_index == len(spans) - 1
        dropped = (a - prev_end) + (len(grid) - b if last else 0)  # before this piece; the last also after it
        prev_end = b
        summary = {
            "log_episode": i, "piece": p_index, "pieces": len(spans), "frames_grid": len(grid),
            "frames_kept": int(b - a), "frames_dropped": int(dropped),
            "frames_invalid": int((~ok_all[keep]).sum()), "missing_per_stream": missing,
            "zero_stamps_fallback": {k: v for k, v in zero_stamps.items() if v},
            "stamps_reordered": {k: v for k, v in reordered.items() if v},
            "latency": {name: {**latency_stats(held[name][1][keep]), **_transport(window[streams[name]])}
                        for name in streams},
            "events_after_last_frame": {k: v for k, v in lost_events.items() if v},
            "grid_start_s": round(origin_ns * 1e-9, 9), "stamp_origin_ns": origin_ns,
            "log_info": {k: v for k, v in info.items() if k not in ("task", "instruction", "condition")},
        }
        pieces.append(Episode(str(path), i, info["task"], info["instruction"], info["condition"], frames, events,
                              summary))
    return pieces


def _event_frames(tm, info: dict, window, kept_grid: np.ndarray) -> dict[str, tuple[np.ndarray, list[str]]]:
    """Per event stream: the kept frame each event goes to (the first at or after it; -1 after the last)
    and each event's kind."""
    event_at = {}
    for ename, espec in _event_specs(tm, info).items():
        msgs = window.get(espec.topic, [])
        times = np.array([M.header_stamp_s(m.msg) or m.log_time_ns * 1e-9 for m in msgs])
        kinds = [str(M.json_string(m.msg, m.msgtype).get(espec.kind_field, "")) for m in msgs]
        event_at[ename] = (event_frames(times, kept_grid) if len(msgs) else np.zeros(0, int), kinds)
    return event_at


def _episode_info(path, i, cfg: ImportConfig, window, info: dict) -> dict:
    """The episode's task, instruction and condition: the config's, else the info topic's, else the file
    name's or metadata's (``info``); the task from the instruction when none is named."""
    tm = cfg.topic_map
    info = {**info, **{k: v for k, v in (("task", cfg.task), ("instruction", cfg.instruction),
                                         ("condition", cfg.condition)) if v}}
    if tm.episode.info_topic and tm.episode.info_topic != tm.episode.marker_topic:
        for m in window.get(tm.episode.info_topic, [])[:1]:
            info = {**info, **{k: str(v) for k, v in M.json_string(m.msg, m.msgtype).items()},
                    **{k: v for k, v in (("task", cfg.task), ("instruction", cfg.instruction),
                                         ("condition", cfg.condition)) if v}}
    if not info.get("task") and info.get("instruction"):
        info["task"] = task_from_instruction(info["instruction"])
    for key in ("instruction", "condition"):
        if not info.get(key):
            raise LogError(str(path), f"no {key} for the episode: give it in the log ({tm.episode.info_topic or 'info topic'}"
                           f", metadata {tm.episode.metadata_name or '-'}), the file name pattern or {key}=...", i)
    if info["condition"] not in CONDITIONS:
        raise LogError(str(path), f"condition {info['condition']!r}, expected one of {CONDITIONS}", i)
    return info


def _read_streams(path, i, tm, streams, window, names_out):
    """Each stream's messages of the episode in stamp order: stamps (s and ns), the samples (camera
    messages, or the vectors), and per stream the zero-stamp fallbacks and reordered messages."""
    stamps, stamps_ns, samples, zero_stamps, reordered = {}, {}, {}, {}, {}
    for name, topic in streams.items():
        msgs = window.get(topic, [])
        if not msgs:
            raise LogError(str(path), f"missing topic {topic}: no messages in this episode", i)
        stamps_ns[name], order, zero_stamps[name], reordered[name] = _stamps(path, i, topic, msgs, tm.stamp_reorder_s)
        stamps[name] = stamps_ns[name] * 1e-9  # float seconds for the grid; the columns use the exact ns
        msgs = [msgs[j] for j in order]
        if name in tm.cameras:
            first = _image_signature(path, i, topic, 0, msgs[0])
            for j, m in enumerate(msgs):
                sig = _image_signature(path, i, topic, j, m)
                if sig != first:
                    raise LogError(str(path), f"topic {topic}: image encoding/shape changed mid-log at message "
                                   f"{j}: {first[1:]} -> {sig[1:]}", i)
            samples[name] = msgs
        else:
            spec = vector_streams(tm)[name]
            samples[name] = _vectors(path, i, topic, spec, msgs, names_out, name)
    return stamps, stamps_ns, samples, zero_stamps, reordered


def _spans(path, i, cfg: ImportConfig, grid, ok: dict[str, np.ndarray], ok_all) -> list[tuple[int, int]]:
    """The grid ranges ``[a, b)`` that become LeRobot episodes, by ``cfg.on_gap`` (missing frames at the
    start or end of the episode are only trimmed; a gap is a run of missing frames between kept ones)."""
    runs = ok_runs(ok_all)
    gaps = [(runs[k][1], runs[k + 1][0]) for k in range(len(runs) - 1)]
    if gaps and cfg.on_gap == "reject":
        a, b = gaps[0]
        why = sorted(name for name, o in ok.items() if not o[a:b].all())
        raise LogError(str(path), f"{len(gaps)} gap(s) inside the episode; the first: frames {a}..{b - 1} "
                       f"({(b - a) / cfg.topic_map.fps:.3f} s from {grid[a] - grid[0]:.3f} s after the first grid "
                       f"frame) where {why} are older than their max age; on_gap=reject", i)
    spans = [(runs[0][0], runs[-1][1])] if cfg.on_gap == "keep" and runs else runs
    long_enough = [(a, b) for a, b in spans if b - a >= cfg.min_frames]
    if not long_enough:
        kept = max((b - a for a, b in spans), default=0)
        missing = {name: int((~o).sum()) for name, o in ok.items()}
        raise LogError(str(path), f"only {kept} frames kept of {len(grid)} (min_frames={cfg.min_frames}"
                       + (f", longest of {len(spans)} pieces split at gaps" if len(spans) > 1 else "")
                       + f"); frames missing per stream: {missing}", i)
    return long_enough


def _transport(msgs: list[RawMessage]) -> dict[str, float]:
    """Log time minus header stamp (ms): how late samples were logged (0 for zero stamps)."""
    d = np.array([(m.log_time_ns * 1e-9 - M.header_stamp_s(m.msg)) * 1e3 for m in msgs
                  if M.header_stamp_s(m.msg)])
    if not len(d):
        return {"log_minus_stamp_mean_ms": 0.0}
    return {"log_minus_stamp_mean_ms": round(float(d.mean()), 3),
            "log_minus_stamp_max_ms": round(float(d.max()), 3)}


def _vectors(path, i, topic, spec, msgs, names_out, name) -> np.ndarray:
    try:
        names = M.vector_names(msgs[0].msg, msgs[0].msgtype, spec.field, list(spec.names))
    except ValueError as err:
        raise LogError(str(path), f"topic {topic}: {err}", i) from err
    if names_out.setdefault(name, names) != names:
        raise LogError(str(path), f"topic {topic}: names {names} differ from an earlier episode's "
                       f"{names_out[name]}", i)
    out = np.empty((len(msgs), len(names)), np.float64)
    for j, m in enumerate(msgs):
        try:
            if m.msgtype != msgs[0].msgtype:
                raise ValueError(f"message type changed mid-log: {msgs[0].msgtype} -> {m.msgtype}")
            if not spec.names and m.msgtype == "sensor_msgs/msg/JointState" and list(m.msg.name) != names:
                raise ValueError(f"shape changed mid-log: joint names {names} -> {list(m.msg.name)}")
            out[j] = M.vector(m.msg, m.msgtype, spec.field, names)
        except ValueError as err:
            raise LogError(str(path), f"topic {topic}: message {j}: {err}", i) from err
    bad = np.flatnonzero(~np.isfinite(out).all(axis=1))
    if len(bad):
        j = int(bad[0])
        raise LogError(str(path), f"topic {topic}: NaN/Inf in {spec.field} at message {j} "
                       f"(values {out[j].tolist()}); {len(bad)} such message(s)", i)
    return out


def _images(path, i, topic, msgs, index, size_hw) -> np.ndarray:
    """Decodes only the samples the grid uses, each once (a held sample repeats)."""
    cache: dict[int, np.ndarray] = {}
    first_hw = None
    out = np.empty((len(index), *size_hw, 3), np.uint8)
    for k, j in enumerate(index.tolist()):
        if j not in cache:
            try:
                cache[j], hw = M.decode_image(msgs[j].msg, msgs[j].msgtype, size_hw)
            except ValueError as err:
                raise LogError(str(path), f"topic {topic}: message {j}: {err}", i) from err
            first_hw = first_hw or hw
            if hw != first_hw:
                raise LogError(str(path), f"topic {topic}: image shape changed mid-log at message {j}: "
                               f"{first_hw} -> {hw}", i)
        out[k] = cache[j]
    return out
