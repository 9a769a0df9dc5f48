"""``plant-emulator titrate``: a plant's titration curve, its bands and the Fig. 5 experiment, as JSON and plots.

The numbers a controls engineer reads before tuning a pH loop: where neutral sits in base share, how wide pH
7 ± 0.2 and 6–8 are in share (how exactly the flows must be delivered), the curve's slope there, and the time the
paper's Fig. 5 experiment spends in each pH region on this plant.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ..chemistry.labtitration import LabTitration, lab_titration
from ..chemistry.titration import (
    FIG5_REGIONS,
    TitrationStreams,
    band_width,
    batch_curve,
    fig5_criterion,
    region_times,
    share_at_ph,
    share_curve,
)
from ..plants.henson_seborg import HensonSeborgParams
from ..plants.params import PlantParams
from ..plants.plant import Plant
from ..resources import package_version

__all__ = [
    "FIG5_BASE_VALVE_PCT",
    "FIG5_CO2_GRID",
    "Fig5Run",
    "fig5_carbonate",
    "lab_csv",
    "lab_feeds",
    "pilot_streams",
    "run_fig5",
    "run_lab",
    "streams_for",
    "titration_report",
    "with_base_co2",
    "write_plots",
]

FIG5_BASE_VALVE_PCT = 10.0
"""Fig. 5 experiment: the base valve's constant opening. The paper gives no flow; the time in each region scales
with 1/flow but their ratios do not (the tank's invariants move on one straight line whatever the flow), so any
opening gives the same criterion on the true pH. 10 % (0.1 L/min, a 25 min residence time) makes the regions
last tens of seconds, long against the 5 s electrode. The criterion is judged on the true pH: at the least
carbonate that meets it the margin is ~1 s in 14, inside what the meter's noise and lag blur."""


def pilot_streams(params: PlantParams) -> TitrationStreams:
    """The pilot plant's titration: its acid feed against its base feed, at nominal strengths."""
    return TitrationStreams(params.acidbase(), params.feed_state("acid"), params.feed_state("base"))


def streams_for(params: PlantParams | HensonSeborgParams) -> TitrationStreams:
    """A plant's titration. Henson–Seborg: its acid and buffer streams at their nominal ratio (what the base flow
    works against) against its base stream."""
    if isinstance(params, PlantParams):
        return pilot_streams(params)
    q1, q2, _ = params.nominal_flows()
    a, b, c = params.acid, params.buffer, params.base
    acid = ((q1 * a.wa_mol_l + q2 * b.wa_mol_l) / (q1 + q2), (q1 * a.wb_mol_l + q2 * b.wb_mol_l) / (q1 + q2))
    return TitrationStreams(params.acidbase(), acid, (c.wa_mol_l, c.wb_mol_l))


@dataclass(frozen=True)
class Fig5Run:
    t_s: npt.NDArray[np.float64]
    true_ph: npt.NDArray[np.float64]
    ph: npt.NDArray[np.float64]


def run_fig5(
    params: PlantParams,
    *,
    base_valve_pct: float = FIG5_BASE_VALVE_PCT,
    dt_s: float = 0.1,
    stop_ph: float = 12.0,
    t_max_s: float = 20000.0,
    seed: int = 1,
) -> Fig5Run:
    """The paper's Fig. 5 experiment on the production plant model: the tank at its initial pH (3), the acid
    valve shut and the base valve settled at ``base_valve_pct`` from t = 0 (constant flows), stepped until the
    true pH reaches ``stop_ph`` (bounded by ``t_max_s``)."""
    data = params.model_dump()
    data["acid_line"]["initial_valve_pct"] = 0.0
    data["base_line"]["initial_valve_pct"] = base_valve_pct
    plant = Plant(PlantParams.model_validate(data), seed=seed)
    t, true_ph, ph = [0.0], [plant.snapshot().true_ph], [plant.snapshot().ph]
    for _ in range(int(t_max_s / dt_s)):
        plant.step(dt_s)
        snap = plant.snapshot()
        t.append(snap.time_s)
        true_ph.append(snap.true_ph)
        ph.append(snap.ph)
        if snap.true_ph >= stop_ph:
            break
    return Fig5Run(np.array(t), np.array(true_ph), np.array(ph))


FIG5_CO2_GRID = 0.001
"""Step of the carbonate search, in mol CO2 per mol NaOH (0.1 %)."""


def with_base_co2(params: PlantParams, co2_per_naoh: float) -> PlantParams:
    """``params`` with the base feed carrying ``co2_per_naoh`` mol of absorbed CO2 per mol of its reagent."""
    data = params.model_dump()
    impurities = {k: v for k, v in data["base_line"]["impurities"].items() if k != "co2"}
    if co2_per_naoh > 0.0:
        impurities["co2"] = co2_per_naoh
    data["base_line"]["impurities"] = impurities
    return PlantParams.model_validate(data)


def fig5_carbonate(params: PlantParams, *, grid: float = FIG5_CO2_GRID, limit: float = 0.1) -> float:
    """The pilot plant's carbonate figure by the criterion written down before any controller ran: the
    smallest CO2 content of the base feed, on a ``grid`` of mol per mol NaOH, at which the Fig. 5 experiment's
    true pH crosses 6–8 slower than 4–6 and than 8–10 (`fig5_criterion`).

    The smallest, because every larger figure also fits the paper's words and more buffer only makes control
    easier: the least buffer that reproduces Fig. 5 is the figure least kind to a controller.
    """
    for k in range(round(limit / grid) + 1):
        f = round(k * grid, 12)
        run = run_fig5(with_base_co2(params, f))
        if fig5_criterion(region_times(run.t_s, run.true_ph)):
            return f
    raise ValueError(f"no carbonate up to {limit} mol/mol reproduces Fig. 5")


def _slope_per_share(streams: TitrationStreams, ph: float) -> float:
    """dpH/d(share) at ``ph`` (central difference over ±0.01 pH)."""
    return 0.02 / (share_at_ph(streams, ph + 0.01) - share_at_ph(streams, ph - 0.01))


def titration_report(
    name: str, params: PlantParams | HensonSeborgParams, *, fig5: Fig5Run | None = None
) -> dict[str, Any]:
    """Everything ``titrate`` prints: bands, slopes, and on the pilot plants the Fig. 5 region times."""
    streams = streams_for(params)
    chem = streams.chemistry
    report: dict[str, Any] = {
        "plant": name,
        "systems": {s.name: [round(p, 4) for p in s.pka] for s in chem.systems},
        "acid_side": list(streams.acid),
        "base": list(streams.base),
        "neutral_share": share_at_ph(streams, 7.0),
        "band_6p8_7p2_share": band_width(streams, 6.8, 7.2),
        "band_6_8_share": band_width(streams, 6.0, 8.0),
        "band_4_6_share": band_width(streams, 4.0, 6.0),
        "band_8_10_share": band_width(streams, 8.0, 10.0),
        "slope_ph_per_share_at_7": _slope_per_share(streams, 7.0),
    }
    if isinstance(params, PlantParams):  # the paper's Fig. 5 is an experiment on its pilot plant
        run = fig5 if fig5 is not None else run_fig5(params)
        true_times = region_times(run.t_s, run.true_ph)
        meter_times = region_times(run.t_s, run.ph)
        report["fig5"] = {
            "base_valve_pct": FIG5_BASE_VALVE_PCT,
            "seconds_true_ph": true_times.as_json(),
            "seconds_measured_ph": meter_times.as_json(),
            "criterion_true_ph": fig5_criterion(true_times),
            "criterion_measured_ph": fig5_criterion(meter_times),
            "criterion": "crossing 6-8 takes longer than crossing 4-6 and than crossing 8-10",
        }
    return report


def write_plots(
    reports: list[tuple[dict[str, Any], PlantParams | HensonSeborgParams, Fig5Run | None]], out_dir: Path
) -> list[Path]:
    """titration.png (pH against share and against base added, each plant) and fig5.png; needs matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # the optional [plot] extra
        raise RuntimeError("plots need matplotlib: pip install 'phplc[plot]'") from exc
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.5))
    for rep, params, _ in reports:
        streams = streams_for(params)
        s7 = rep["neutral_share"]
        shares = np.linspace(max(0.0, s7 - 0.05), min(1.0, s7 + 0.05), 801)
        ax1.plot(shares, share_curve(streams, shares), label=rep["plant"])
        r7 = s7 / (1.0 - s7)
        v = np.linspace(0.9 * r7, 1.1 * r7, 801)
        ax2.plot(v, batch_curve(streams, v), label=rep["plant"])
        lo = max(3.5, streams.ph_at_share(0.0) + 0.05)
        hi = min(11.5, streams.ph_at_share(1.0) - 0.05)
        phs = np.linspace(lo, hi, 161)
        slopes = [_slope_per_share(streams, p) for p in phs]
        ax3.semilogy(phs, slopes, label=rep["plant"])
    ax1.set(xlabel="base share F_base / F_total", ylabel="pH", title="continuous: steady pH against share")
    ax2.set(xlabel="volumes of base per volume of acid", ylabel="pH", title="batch titration")
    ax3.set(xlabel="pH", ylabel="dpH / d(share)", title="gain of the titration curve")
    for ax in (ax1, ax2, ax3):
        ax.grid(True, alpha=0.3)
        ax.legend()
    for ax in (ax1, ax2):
        ax.axhspan(6.8, 7.2, color="g", alpha=0.15)
    fig.tight_layout()
    paths = [out_dir / "titration.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for rep, _, run in reports:
        if run is None:
            continue
        ax.plot(run.t_s, run.true_ph, label=f"{rep['plant']} (true)")
        ax.plot(run.t_s, run.ph, lw=0.6, alpha=0.6, label=f"{rep['plant']} (meter)")
    for lo, _ in FIG5_REGIONS[1:]:
        ax.axhline(lo, color="k", lw=0.4, alpha=0.5)
    ax.set(xlabel="time (s)", ylabel="pH", title="Fig. 5 experiment: base valve at 10 %, acid shut, from pH 3")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "fig5.png")
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


def format_table(rep: dict[str, Any]) -> str:
    """A few lines of text for a terminal."""
    lines = [
        f"plant {rep['plant']}: weak acid systems {rep['systems'] or 'none'}",
        f"  neutral (pH 7) at base share {rep['neutral_share']:.6f}",
        f"  pH 6.8-7.2 is {rep['band_6p8_7p2_share']:.3e} of share wide; 6-8 {rep['band_6_8_share']:.3e}; "
        f"4-6 {rep['band_4_6_share']:.3e}; 8-10 {rep['band_8_10_share']:.3e}",
        f"  slope at pH 7: {rep['slope_ph_per_share_at_7']:.4g} pH per unit share",
    ]
    f5 = rep.get("fig5")
    if f5 is not None:
        lines += [
            "  Fig. 5 (s per region, true pH): "
            + ", ".join(f"{k} {v:.1f}" for k, v in f5["seconds_true_ph"].items() if math.isfinite(v)),
            f"  Fig. 5 criterion ({f5['criterion']}): {'holds' if f5['criterion_true_ph'] else 'fails'}",
        ]
    return "\n".join(lines)


def dumps(reports: list[dict[str, Any]]) -> str:
    return json.dumps(reports if len(reports) > 1 else reports[0], indent=2)


def _recipe_text(recipe: dict[str, float]) -> str:
    return ", ".join(f"{name} {c:.6g} mol/L" for name, c in recipe.items())


def lab_feeds(params: PlantParams | HensonSeborgParams) -> tuple[TitrationStreams, str, str, list[str]]:
    """What a lab titration of the plant mixes: the streams, what the sample and the titrant are, and notes.

    The pilot: its acid feed's recipe against its base feed's, at the strengths of the plant file. Henson–Seborg
    has no acid and base feed tanks, only streams: its acid stream q1 is the sample, its base stream q3 the
    titrant, and its buffer stream q2 is left out (it is a process stream the plant mixes in, not in the acid).
    """
    if isinstance(params, PlantParams):
        acid, base = params.acid_line.recipe(), params.base_line.recipe()
        return pilot_streams(params), f"the acid feed, {_recipe_text(acid)}", f"the base feed, {_recipe_text(base)}", []
    a, c = params.acid, params.base
    streams = TitrationStreams(params.acidbase(), (a.wa_mol_l, a.wb_mol_l), (c.wa_mol_l, c.wb_mol_l))
    return (
        streams,
        f"the acid stream q1 (Wa {a.wa_mol_l:.6g}, Wb {a.wb_mol_l:.6g} mol/L: HNO3)",
        f"the base stream q3 (Wa {c.wa_mol_l:.6g}, Wb {c.wb_mol_l:.6g} mol/L: NaOH with a trace of NaHCO3)",
        [
            "Henson-Seborg has streams, not feed tanks: the acid feed is taken as its acid stream q1, the base "
            "as its base stream q3; the buffer stream q2 (NaHCO3) is left out of the sample (a process stream)"
        ],
    )


def run_lab(
    params: PlantParams | HensonSeborgParams,
    *,
    sample_ml: float = 100.0,
    to_ph: float | None = None,
    max_dph: float = 0.1,
    min_increment_ml: float = 0.01,
    max_increment_ml: float = 1.0,
    max_base_ml: float | None = None,
    noise_sd_ph: float = 0.0,
    seed: int = 0,
) -> tuple[LabTitration, list[str]]:
    """The plant's lab titration (default end: 0.5 below the base's own pH, which the mix only approaches)."""
    streams, sample, titrant, notes = lab_feeds(params)
    comments = [f"sample: {sample_ml:g} ml of {sample}", f"titrant: {titrant}", *notes]
    end = streams.chemistry.ph(streams.base) - 0.5 if to_ph is None else to_ph
    result = lab_titration(
        streams,
        sample_ml=sample_ml,
        end_ph=end,
        max_dph=max_dph,
        min_increment_ml=min_increment_ml,
        max_increment_ml=max_increment_ml,
        max_base_ml=max_base_ml,
        noise_sd_ph=noise_sd_ph,
        seed=seed,
    )
    noise = f"reading noise sd {noise_sd_ph:g} pH, seed {seed}" if noise_sd_ph > 0.0 else "exact (no reading noise)"
    comments += [
        f"dosing: pH step <= {max_dph:g} per addition, increments {min_increment_ml:g}..{max_increment_ml:g} ml "
        f"on a 0.0001 ml grid; end at pH {end:.4g} or {result.max_base_ml:g} ml of base",
        f"pH: the mixture's equilibrium pH (plant_emulator.chemistry.acidbase), 25 C, {noise}",
    ]
    return result, comments


def lab_csv(plant: str, result: LabTitration, comments: list[str]) -> str:
    """The titration as CSV, ``base_ml,ph`` after ``#`` comment lines; date-free, so the same inputs give the
    same file byte for byte."""
    head = [f"plant-emulator {package_version()} titrate --lab: plant {plant}", *comments]
    lines = [f"# {c}" for c in head] + ["base_ml,ph"]
    lines += [f"{v:.4f},{ph:.4f}" for v, ph in zip(result.base_ml, result.ph, strict=True)]
    return "\n".join(lines) + "\n"
