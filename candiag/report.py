"""The health report (pure): one object for people and scripts, built from
the observers, the frame statistics, the process samples and the agent's
state. ``candiag status --json`` and ``candiag check --json`` print it; the
keys are documented in README.md.
"""

from __future__ import annotations

from typing import Any, Mapping

from .model.types import PLAIN_MODE, Kind, Model, ObserverState, ObserverType
from .observers import BusState, Emcy, Heartbeat, Periodic, ProcessSample
from .observers.base import ObserverLogic
from .observers.frames import FrameRouter


def build_report(model: Model, logics: Mapping[str, ObserverLogic], now: float, *,
                 routers: Mapping[str, FrameRouter] | None = None,
                 samples: Mapping[str, ProcessSample | None] | None = None,
                 cpu_percent: Mapping[str, float] | None = None,
                 started: float | None = None, agent: dict | None = None,
                 channel: dict | None = None) -> dict[str, Any]:
    routers = routers or {}
    samples = samples or {}
    elapsed = max(now - started, 1e-9) if started is not None else None
    observers = [logic.status(now) for logic in logics.values()]
    violated = [o["id"] for o in observers if o["state"] == ObserverState.VIOLATED.value]
    # healthy means every observer seen ok: one still unknown (start-up, a
    # reset, a stale trigger) says nothing yet, and the report names it
    unknown = [o["id"] for o in observers if o["state"] == ObserverState.UNKNOWN.value]
    report: dict[str, Any] = {
        "model": model.name,
        "healthy": not violated and not unknown,
        "violated": violated,
        "unknown": unknown,
        "uptime_s": round(elapsed, 3) if elapsed is not None else None,
        "buses": [_bus(model, cid, logics, routers.get(cid), now, elapsed)
                  for cid, c in model.components.items() if c.kind is Kind.BUS],
        "nodes": [_node(model, cid, logics, now)
                  for cid, c in model.components.items() if c.kind is Kind.CANOPEN_NODE],
        "services": [_service(model, cid, logics, samples, cpu_percent or {}, now)
                     for cid, c in model.components.items() if c.kind is Kind.SERVICE],
        "observers": observers,
        "components": {cid: c.kind.value for cid, c in model.components.items()},
    }
    if channel is not None:
        report["channel"] = channel
    if agent is not None:
        report["agent"] = agent
    return report


def _of_type(model: Model, logics: Mapping[str, ObserverLogic], otype: ObserverType, target: str):
    for oid, spec in model.observers.items():
        if spec.type is otype and (spec.component == target or spec.connection == target) and oid in logics:
            yield logics[oid]


def _bus(model: Model, cid: str, logics, router: FrameRouter | None, now: float,
         elapsed: float | None) -> dict:
    comp = model.components[cid]
    state = next(_of_type(model, logics, ObserverType.BUS_STATE, cid), None)
    out: dict[str, Any] = {"id": cid, "interface": comp.params["interface"],
                           "channel": comp.params["channel"], "bitrate": comp.params["bitrate"],
                           "state": state.state.value if state else ObserverState.UNKNOWN.value,
                           "detail": state.current_detail(now) if state else ""}
    if router is not None and elapsed:
        stats = router.stats
        out.update({
            "frames": stats.frames, "bits": round(stats.bits), "frames_per_s": round(stats.frames / elapsed, 1),
            "load_percent": round(stats.load_percent(comp.params["bitrate"], elapsed), 2),
            "error_frames": stats.error_frames, "remote_frames": stats.remote_frames,
            "unwatched_frames": stats.unwatched,
            "error_frames_by_class_total": dict(sorted(stats.error_classes.items())),
        })
        ids = []
        periodic = {model.connections[o.spec.connection].cob_id: o for o in logics.values()
                    if isinstance(o, Periodic) and o.spec.connection is not None
                    and model.connections[o.spec.connection].via == cid}
        for cob_id, (count, first, last) in sorted(stats.per_id.items()):
            entry: dict[str, Any] = {"id": f"0x{cob_id:03X}", "frames": int(count),
                                     "frames_per_s": round(count / elapsed, 1),
                                     "last_seen_s": round(now - last, 3)}
            if cob_id in periodic:
                entry.update(periodic[cob_id].gaps())
            if cob_id in stats.gaps:
                entry["gap_histogram"] = stats.gaps[cob_id].to_json()
            ids.append(entry)
        out["ids"] = ids
    if isinstance(state, BusState):
        out["error_frames_by_class"] = dict(sorted(state.by_class.items()))
        out["error_rate_per_s"] = state.rate(now)
        out["controller_state"] = state.controller_state()
        out.update(state.controller_status())
    return out


def _node(model: Model, cid: str, logics, now: float) -> dict:
    comp = model.components[cid]
    out: dict[str, Any] = {"id": cid, "node_id": comp.params["node_id"], "bus": comp.params["bus"],
                           "nmt_state": None, "heartbeat_age_s": None, "emcy": None,
                           "state": ObserverState.UNKNOWN.value}
    hb = next(_of_type(model, logics, ObserverType.HEARTBEAT, f"{cid}.heartbeat"), None)
    if isinstance(hb, Heartbeat):
        out["state"] = hb.state.value
        out["nmt_state"] = hb.nmt.value if hb.nmt else None
        out["heartbeat_age_s"] = round(now - hb.last, 3) if hb.last is not None else None
        out["unexpected_bootups"] = hb.unexpected_bootups
    emcy = next(_of_type(model, logics, ObserverType.EMCY, cid), None)
    if isinstance(emcy, Emcy):
        out["emcy"] = emcy.active.text if emcy.active else None
        out["emcy_count"] = emcy.count
        if emcy.state is ObserverState.VIOLATED:
            out["state"] = ObserverState.VIOLATED.value
    return out


def _service(model: Model, cid: str, logics, samples, cpu_percent, now: float) -> dict:
    sample = samples.get(cid)
    states = [logics[o].state for o, spec in model.observers.items()
              if o in logics and (spec.component == cid or
                                  (spec.connection is not None and model.connections[spec.connection].producer == cid))]
    if ObserverState.VIOLATED in states:
        state = ObserverState.VIOLATED.value
    elif states and all(s is ObserverState.OK for s in states):
        state = ObserverState.OK.value
    else:
        state = ObserverState.UNKNOWN.value
    last = None
    for oid, spec in model.observers.items():
        logic = logics.get(oid)
        if spec.connection is None or logic is None or model.connections[spec.connection].producer != cid:
            continue
        seen = getattr(logic, "last", None) or getattr(logic, "last_request", None) \
            or getattr(logic, "last_answer", None)
        if seen is not None and (last is None or seen > last):
            last = seen
    return {
        "id": cid, "state": state,
        "backend": model.components[cid].params.get("backend"),
        "alive": bool(sample and sample.alive and not sample.zombie) if cid in samples else None,
        "pid": sample.pid if sample else None,
        "threads": sample.threads if sample else None,
        "cpu_s": round(sample.cpu_s, 3) if sample else None,
        "cpu_percent": round(cpu_percent[cid], 1) if cid in cpu_percent else None,
        "rss_mb": round(sample.rss_mb, 1) if sample else None,
        "rss_bytes": int(sample.rss_mb * 1024 * 1024) if sample else None,
        "last_event_s": round(now - last, 3) if last is not None else None,
    }


def _verdict(report: dict) -> str:
    if report["violated"]:
        return f"FAULTS ({', '.join(report['violated'])})"
    if report.get("unknown"):
        return f"NOT HEALTHY: unknown ({', '.join(report['unknown'])})"
    return "healthy" if report["healthy"] else "NOT HEALTHY"


def render_report(report: dict) -> str:
    """The report at a glance, for a terminal."""
    mark = {"ok": "ok ", "violated": "BAD", "unknown": " ? "}
    lines = [f"candiag: model {report['model']}: " + _verdict(report)]
    agent = report.get("agent")
    if agent:
        lines.append(f"  agent {agent.get('phase', '?')}"
                     + (f", given up: {', '.join(agent['given_up'])}" if agent.get("given_up") else ""))
        for comp, safe in (agent.get("safe_state") or {}).items():
            lines.append(f"  safe state {comp}: {safe['state']}"
                         + (f" ({safe['error']})" if safe.get("error") else ""))
        log = agent.get("event_log")
        if log and not log["ok"]:
            lines.append(f"  event log failed: {log['error']}; {log['pending']} events waiting"
                         + (f", {log['dropped']} dropped" if log["dropped"] else ""))
        diag = agent.get("last_diagnosis")
        if diag:
            moded = "".join(f"; {c}: {m}" for c, m in diag.get("modes", {}).items() if m != PLAIN_MODE)
            lines.append(f"  last diagnosis: {{{', '.join(diag['components'])}}}{moded} "
                         f"({diag.get('ago_s', '?')} s ago)")
        rep = agent.get("last_repair")
        if rep:
            lines.append(f"  last repair: {{{', '.join(rep['components'])}}} restart "
                         f"{', '.join(rep['restart'])}; ok={rep['ok']}")
    lines.append("buses:")
    for b in report["buses"]:
        errors = ", ".join(f"{k} {v}" for k, v in b.get("error_frames_by_class", {}).items()) or "none"
        lines.append(f"  [{mark[b['state']]}] {b['id']:<8} {b['interface']}:{b['channel']}  "
                     f"load {b.get('load_percent', '-')} %  {b.get('frames_per_s', '-')} frames/s  "
                     f"error frames: {errors}  {b['detail']}")
        if "controller" in b:
            counters = f" TEC {b['tec']} REC {b['rec']}" if b.get("tec") is not None else ""
            passed = f"; passed through {', '.join(b['controller_states'])}" if b["controller_states"] else ""
            lines.append(f"      controller {b['controller']}{counters}{passed}")
        kernel = b.get("kernel")
        if kernel:
            lines.append(f"      kernel: {kernel['state']} TEC {kernel['tec']} REC {kernel['rec']}"
                         + "".join(f", {k.replace('_', ' ')} {v}" for k, v in kernel["counts"].items()))
    if report["nodes"]:
        lines.append("CANopen nodes:")
    for n in report["nodes"]:
        age = f"{n['heartbeat_age_s'] * 1e3:.0f} ms" if n["heartbeat_age_s"] is not None else "-"
        lines.append(f"  [{mark[n['state']]}] {n['id']:<8} id {n['node_id']:<3} "
                     f"{n['nmt_state'] or '-':<16} heartbeat {age:<8} EMCY {n['emcy'] or 'none'}")
    lines.append("services:")
    for s in report["services"]:
        last = f"{s['last_event_s'] * 1e3:.0f} ms" if s["last_event_s"] is not None else "-"
        cpu = f"{s['cpu_percent']} %" if s["cpu_percent"] is not None else "-"
        alive = {True: "alive", False: "DEAD", None: "?"}[s["alive"]]
        lines.append(f"  [{mark[s['state']]}] {s['id']:<15} {alive:<5} pid {s['pid'] or '-':<7} "
                     f"threads {s['threads'] if s['threads'] is not None else '-':<3} cpu {cpu:<7} "
                     f"last event {last}")
    lines.append("observers:")
    for o in report["observers"]:
        lines.append(f"  [{mark[o['state']]}] {o['id']:<20} {o['type']:<17} since {o['since_s']:>8.1f} s  {o['detail']}")
    return "\n".join(lines)
