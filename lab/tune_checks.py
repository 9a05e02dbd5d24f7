"""The tables that check `fasa tune`'s search, for results/tune/README.md: its error rate and cost on simulated
problems with a known answer (results/tune/simulation.json), the committed sweeps and tune runs replayed
through it (results/tune/replay.json), and `fasa calibrate` held against the committed static curves
(results/calibrate/validation.json). Each fills its own generated block of the page.

    python -m lab.tune_checks --readme results/tune/README.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lab.tuned import policy_kind

SIMULATION = Path("results/tune/simulation.json")
REPLAY = Path("results/tune/replay.json")
VALIDATION = Path("results/calibrate/validation.json")
SIMULATION_BLOCK = "tune-simulation"
REPLAY_BLOCK = "tune-replay"
VALIDATION_BLOCK = "calibrate-validation"
SAFE_END_STATISTIC = "mean_upper95"
"""The statistic calibrate's safe end uses (fasa.eval.calibrate.safe_end), whose rows the table shows."""


def simulation_table(sim: dict) -> str:
    """Per simulated problem: the wrong answers with their interval, how often and how fast the answer beat K,
    and the episodes spent."""
    lines = [
        "| problem | runs | answers losing more than the margin | 95 % CI | found a faster schedule | mean calls of "
        "the answer (fastest truly kept) | mean episodes |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in sim["problems"].items():
        lo, hi = row["error_ci95"]
        lines.append(
            f"| {name}, baseline {100 * row['baseline_rate']:.0f} % | {row['runs']} | {row['wrong']} "
            f"({100 * row['error_rate']:.1f} %) | {100 * lo:.1f}-{100 * hi:.1f} % | "
            f"{100 * row['found_a_faster_schedule']:.1f} % | {row['mean_calls']:.2f} "
            f"({row['fastest_truly_kept_calls']:g}) | {row['mean_episodes']:.0f} |"
        )
    naive = sim["naive_repeated_looks_on_the_plateau"]
    lines += [
        "",
        f"The contract: {sim['contract']} (K = {sim['K']}, margin {100 * sim['margin']:g} points, cap "
        f"{sim['max_pairs']} pairs, search version {sim.get('procedure_version', 1)}). Without the correction "
        f"({naive['what']}): {naive['wrong']} of {naive['runs']} runs ({100 * naive['error_rate']:.0f} %) answer with "
        f"a schedule that loses more than the margin on the plateau. `{sim['command']}`",
    ]
    return "\n".join(lines)


def replay_table(replay: dict) -> str:
    """The committed tune runs through the present search, then the sweeps' replay in groups by their pairs."""
    lines = [
        "| tune run | recorded: answer, episodes (search version) | the present search on the same episodes |",
        "|---|---|---|",
    ]
    for t in replay["tune_runs"]:
        now = (
            f"**{t['answer']}**, {t['episodes']:,} episodes"
            if t["complete"]
            else f"had kept {t['kept_so_far']} in {t['episodes']:,} episodes, then needs {t['lacks']}, which the run "
            "never took"
        )
        recorded = f"{t['recorded_answer'] or 'unfinished'}, {t['recorded_episodes']:,}"
        version = t["recorded_procedure_version"]
        lines.append(f"| {t['folder']} | {recorded}{f' (v{version})' if version else ''} | {now} |")
    lines += [
        "",
        "| sweeps (pairs per mode) | count | same | slower (safer) | faster | mean episodes against the sweep's |",
        "|---|---|---|---|---|---|",
    ]
    for pairs, group in replay["by_pairs_per_mode"].items():
        a = group["agreement"]
        lines.append(
            f"| {pairs} | {group['sweeps']} | {a['same']} | {a['slower (safer)']} | {a['faster']} "
            f"| {group['mean_episodes_ratio']:.2f} |"
        )
    own = replay["at_the_sweeps_own_shares"]
    a, oa = replay["agreement"], own["agreement"]
    lines += [
        f"| all | {replay['sweeps']} | {a['same']} | {a['slower (safer)']} | {a['faster']} "
        f"| {replay['mean_episodes_ratio']:.2f} ({replay['episodes']:,} of {replay['sweep_episodes_covered']:,}) |",
        f"| all, alpha split over the sweep's own N | {replay['sweeps']} | {oa['same']} | {oa['slower (safer)']} "
        f"| {oa['faster']} | {own['mean_episodes_ratio']:.2f} ({own['episodes']:,} of "
        f"{own['sweep_episodes_covered']:,}) |",
        "",
        f"`{replay['command']}` (search version {replay.get('procedure_version', 1)}).",
    ]
    return "\n".join(lines)


def _case(row: dict) -> str:
    """ "PickCube-v1 U-Net ddim-16" from a validation row, with "(first recipe)" for a retired policy and
    "(checkpoints/VARIANT, replaced)" for a retraining that a stronger one replaced."""
    task = row["case"].split("-v1-", 1)[0]
    setting = "-".join(row["case"].split("-")[-2:])  # every case name ends in SAMPLER-K
    place = Path(row["policy"]).parent
    if row["policy"].startswith("legacy/"):
        note = " (first recipe)"
    elif place != Path("checkpoints"):
        note = f" ({place.as_posix()}, replaced)"
    else:
        note = ""
    return f"{task}-v1 {policy_kind(row['policy'])} {setting}{note}"


def validation_table(validation: dict) -> str:
    """Calibrate's safe end beside the simulator's fastest kept N on every case, then each statistic's totals."""
    stat = validation["statistics"][SAFE_END_STATISTIC]
    lines = [
        f"The safe end's statistic, {stat['what']}, at the tolerance chosen on the fit split: "
        f"{stat['tolerance_chosen_on_fit']:g} x noise_spread (calibrate's `SAFE_TOLERANCE`).",
        "",
        "| case | split | simulator's N | calibrate's safe end | safe | within 2x |",
        "|---|---|---|---|---|---|",
    ]
    yes = {True: "yes", False: "**no**", None: "-"}
    for row in stat["rows"]:
        kept = row["simulator_fastest_kept_N"]
        simulator = str(kept) if kept is not None else f"> {row['simulator_largest_tested_N']}"
        lines.append(
            f"| {_case(row)} | {row['split']} | {simulator} | {row['calibrate_N']} | {yes[row['safe']]} "
            f"| {yes[row['within_2x']]} |"
        )
    lines += ["", "| statistic | tolerance (fit) | fit safe | held-out safe | held-out within 2x |"]
    lines.append("|---|---|---|---|---|")
    for name, s in validation["statistics"].items():
        lines.append(
            f"| {name} | {s['tolerance_chosen_on_fit']:g} | {s['fit_safe']}/{s['fit_cases']} | "
            f"{s['held_out_safe']}/{s['held_out_cases']} | {s['held_out_within_2x']}/{s['held_out_judged_for_2x']} |"
        )
    fast = validation["fast_end_mean_0.5"]
    lines += [
        "",
        f"Calibrate's old answer, {fast['what']}, is safe on {fast['safe']} of {fast['cases']} cases. "
        f"Target met: {'yes' if validation['target_met'] else 'no'}. {validation['conclusion']}. "
        f"`{validation['command']}`",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--readme", type=Path, default=Path("results/tune/README.md"))
    args = parser.parse_args(argv)
    from fasa.reporting.pages import check_block, write_block

    for block in (SIMULATION_BLOCK, REPLAY_BLOCK, VALIDATION_BLOCK):
        check_block(args.readme, block)
    sim, replay, validation = (json.loads(p.read_text()) for p in (SIMULATION, REPLAY, VALIDATION))
    write_block(args.readme, simulation_table(sim), args.readme.parent, block=SIMULATION_BLOCK)
    write_block(args.readme, replay_table(replay), args.readme.parent, block=REPLAY_BLOCK)
    write_block(args.readme, validation_table(validation), args.readme.parent, block=VALIDATION_BLOCK)
    print(simulation_table(sim) + "\n\n" + replay_table(replay) + "\n\n" + validation_table(validation))


if __name__ == "__main__":
    main()
