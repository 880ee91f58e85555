"""The analyses a study can run on each task's sessions, and what each one needs.

An analysis takes the task's recordings (protocol name -> MCAP path) and returns
its result as the analysis's own ``--json`` object, so a task's ``result`` and
the study's ``mean`` and ``sd`` are keyed like ``hicdev analyze ... --json``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable


@dataclass(frozen=True)
class Analysis:
    name: str
    description: str
    check: Callable[[dict], None]        # protocols (name -> ProtocolFile); ValueError if unfit
    run: Callable[[dict[str, Path]], dict]


def _check_impedance(protocols: dict) -> None:
    for name in ("static", "dynamic"):
        if name not in protocols:
            raise ValueError(f"'impedance' needs protocols named static and dynamic in [protocols], "
                             f"got {', '.join(protocols) or 'none'}")
        if protocols[name].task.kind != name:
            raise ValueError(f"'impedance': protocol {name} ({protocols[name].source}) is a "
                             f"{protocols[name].task.kind} task")


def _within_sd(rep) -> dict:
    """Each result's SD within the simulation (over perturbed trials, over windows): Remark 4.5's SD.

    Keyed like ``nrmse_percent`` and ``nae_percent`` of the --json object; pi has none
    (one fit over the whole static session, as the thesis says under Table 4.3).
    """
    nrmse, nae = {}, {}
    for name, m in rep.dynamic.methods.items():
        nrmse[name] = None if m.nrmse_percent is None else {k: float(v[1]) for k, v in m.nrmse_percent.items()}
        entry = {"pi": None, "D": None, "K": None}
        for key in ("D", "K"):
            if m.nae_percent and key in m.nae_percent:
                entry[key] = [float(v) for v in m.nae_percent[key][1].ravel()]
        nae[name] = entry
    return {"nrmse_percent": nrmse, "nae_percent": nae}


def _run_impedance(recordings: dict[str, Path]) -> dict:
    from hicdev.analysis.recordings import read_session
    from hicdev.analysis.report import analyze_sessions, report_json

    rep = analyze_sessions(read_session(recordings["static"]), read_session(recordings["dynamic"]))
    return {**report_json(rep), "within_sd": _within_sd(rep)}


ANALYSES: dict[str, Analysis] = {
    "impedance": Analysis(
        "impedance", "chapter 4: `hicdev analyze impedance STATIC DYNAMIC --json`, plus the within-simulation "
                     "SDs (within_sd)", _check_impedance, _run_impedance),
}
