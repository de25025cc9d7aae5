"""`tcsm eval`'s report: `<out>/report.md` (tables in the paper's layout, SR / SPL / SuccSPL in
percent with bootstrap 95% confidence intervals over episodes), `<out>/episodes.csv` and the plots
`<out>/*.png`, from every record in the results database.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from sqlite_utils import Database

from tcsm.agent.eval.experiments import EXPERIMENTS, SIZES, units
from tcsm.agent.eval.results import load_records, load_runs, write_csv
from tcsm.agent.eval.stats import bootstrap, bootstrap_mean, metrics


def _cell(value: float, interval: tuple[float, float]) -> str:
    if math.isnan(value):
        return "-"
    return f"{100 * value:.1f} [{100 * interval[0]:.0f}, {100 * interval[1]:.0f}]"


def _table(groups: list[tuple[str, list[dict]]], first: str) -> list[str]:
    lines = [
        f"| {first} | episodes | SR % [95% CI] | SPL % [95% CI] | SuccSPL % [95% CI] | mean steps "
        "| steps per m² explored | BLOS plans per episode | unconfirmed sightings per episode | "
        "goals set aside from afar per episode |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rows in groups:
        m, ci = metrics(rows), bootstrap(rows)
        lines.append(
            f"| {name} | {m['episodes']} | {_cell(m['sr'], ci['sr'])} | "
            f"{_cell(m['spl'], ci['spl'])} | "
            f"{_cell(m['succ_spl'], ci['succ_spl'])} | {_behaviour(rows)} |"
        )
    return lines


def _behaviour(rows: list[dict]) -> str:
    """Mean steps, steps per m² explored (over the episodes that explored), BLOS plans,
    unconfirmed sightings and remembered goals set aside from afar per episode; "-" where the
    records predate the column."""
    steps = sum(r["steps"] for r in rows) / len(rows)
    explored = [r for r in rows if r.get("explored_m2")]
    per_m2 = (
        f"{sum(r['steps'] for r in explored) / sum(r['explored_m2'] for r in explored):.2f}"
        if explored
        else "-"
    )
    counts = []
    for key in ("blos_plans", "unconfirmed_sightings", "set_aside_from_afar"):
        values = [r.get(key) for r in rows]
        counts.append("-" if any(v is None for v in values) else f"{sum(values) / len(values):.2f}")
    return f"{steps:.0f} | {per_m2} | {' | '.join(counts)}"


def _paired(
    records: list[dict],
    condition: str,
    baseline: str,
    same=("scene", "seed", "task_index", "agent_id"),
) -> tuple[int, dict[str, tuple[float, float, float]]]:
    """`condition` minus `baseline` on the same tasks: (pairs, {sr, spl: (mean, low, high)}) in
    fractions, the intervals a bootstrap over the pairs."""
    base = {tuple(r[k] for k in same): r for r in records if r["condition"] == baseline}
    pairs = [
        (r, base[key])
        for r in records
        if r["condition"] == condition and (key := tuple(r[k] for k in same)) in base
    ]
    out = {}
    for metric in ("success", "spl"):
        differences = [float(a[metric]) - float(b[metric]) for a, b in pairs]
        low, high = bootstrap_mean(differences)
        out["sr" if metric == "success" else "spl"] = (
            sum(differences) / len(differences) if pairs else math.nan,
            low,
            high,
        )
    return len(pairs), out


def _gain(value: tuple[float, float, float]) -> str:
    mean, low, high = value
    if math.isnan(mean):
        return "-"
    return f"{100 * mean:+.1f} [{100 * low:+.0f}, {100 * high:+.0f}]"


def _blos_gains(records: list[dict], first: str) -> list[str]:
    """BLOS against the base strategy on the same tasks, per rule, memory and perception: the
    task pairs, the episodes where BLOS fired, the gains, and the SPL gain on those alone."""
    lines = [
        "BLOS against the base strategy on the same tasks (percentage points; brackets: bootstrap "
        "95% intervals over the task pairs); episodes where BLOS fired, and the gain on those "
        "alone:",
        "",
        f"| {first} | task pairs | BLOS fired in | SR gain | SPL gain | SPL gain where it fired |",
        "|---|---|---|---|---|---|",
    ]
    same = ("scene", "seed", "task_index", "agent_id")
    for rule, memory, perception in sorted(
        {(r["rule"], r["memory"], r["perception"]) for r in records}
    ):
        rows = [
            dict(r, condition=r["strategy"])
            for r in records
            if (r["rule"], r["memory"], r["perception"]) == (rule, memory, perception)
        ]
        n, gain = _paired(rows, "BLOS", "base")
        fired = [r for r in rows if r["strategy"] == "BLOS" and r["used_blos"]]
        keys = {tuple(r[k] for k in same) for r in fired}
        _, gain_fired = _paired(
            [r for r in rows if tuple(r[k] for k in same) in keys], "BLOS", "base"
        )
        lines.append(
            f"| {rule} / {memory} / {perception} | {n} | {len(fired)} | {_gain(gain['sr'])} | "
            f"{_gain(gain['spl'])} | {_gain(gain_fired['spl'])} |"
        )
    return lines


def _dynamic_table(groups: list[tuple[str, list[dict]]]) -> list[str]:
    lines = [
        "| memory / free space | map free space | episodes | SR % [95% CI] | SPL % [95% CI] | "
        "stale goal visits per episode [95% CI] | episodes with one |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rows in groups:
        m, ci = metrics(rows), bootstrap(rows)
        stale = [r["stale_goal_visits"] or 0 for r in rows]
        low, high = bootstrap_mean(stale)
        maps = ", ".join(sorted({r["free_space"] or "off" for r in rows}))
        lines.append(
            f"| {name} | {maps} | {m['episodes']} | {_cell(m['sr'], ci['sr'])} | "
            f"{_cell(m['spl'], ci['spl'])} | {sum(stale) / len(stale):.2f} [{low:.2f}, {high:.2f}] "
            f"| {sum(1 for v in stale if v)} |"
        )
    return lines


def _grouped(records: list[dict], key) -> list[tuple[str, list[dict]]]:
    """Records by key, in the order the experiment defines its conditions (then any others)."""
    groups: dict[str, list[dict]] = {}
    for r in records:
        groups.setdefault(key(r), []).append(r)
    order: dict[str, int] = {}
    for name in (
        "stateless",
        "persistent",
        "persistent / off",
        *(u.condition for e in EXPERIMENTS for u in units(e, SIZES["full"])),
    ):
        # a name's first place: "stateless" recurs in later experiments
        order.setdefault(name, len(order))
    return sorted(groups.items(), key=lambda g: (order.get(g[0], len(order)), str(g[0])))


def _percent_axes(ax, xlabel: str, ylabel: str) -> None:
    """Label a plot of percentages (0 and 100 kept off the frame) and show its legend."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(-5, 105)
    ax.legend()


def _save(plt, fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report(out: Path, db: Database) -> Path:
    """Write report.md, episodes.csv and the plots from every record in the results database."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = load_records(db)
    write_csv(out / "episodes.csv", records)
    lines = _preamble(load_runs(db))
    by_experiment = {e: [r for r in records if r["experiment"] == e] for e in EXPERIMENTS}
    lines += _psm_section(by_experiment["psm"], plt, out)
    lines += _memory_size_section(by_experiment["memory-size"], plt, out)
    lines += _multi_agent_section(by_experiment["multi-agent"])
    lines += _ablation_section(by_experiment["ablation"])
    lines += _blos_section(by_experiment["blos"])
    lines += _gamma_section(by_experiment["gamma"])
    lines += _dynamic_section(by_experiment["dynamic"])
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _preamble(runs: list[dict]) -> list[str]:
    """The title, one line per invocation of `tcsm eval`, and how to read the tables."""
    lines = ["# tcsm eval report", ""]
    for run in runs:
        c = json.loads(run["config"])
        lines.append(
            f"- run {run['run_id']}, {run['started']}, tcsm {run['code_version']}: `{c['command']}`"
        )
    return lines + [
        "",
        "SR, SPL and SuccSPL in percent; brackets: bootstrap 95% confidence "
        "intervals over episodes. SuccSPL is the SPL of the successful episodes (SPL / SR).",
        "",
    ]


def _psm_section(psm: list[dict], plt, out: Path) -> list[str]:
    """Table 1: per memory mode, the gains over stateless, and SR / SPL per task index (a plot
    too)."""
    if not psm:
        return []
    lines = ["## Persistent shared memory (Table 1)", ""]
    lines += _table(_grouped(psm, lambda r: r["condition"]), "memory")
    lines += [
        "",
        "Gains over stateless on the same tasks (percentage points; brackets: "
        "bootstrap 95% intervals over the task pairs):",
        "",
        "| memory | task pairs | SR gain | SPL gain |",
        "|---|---|---|---|",
    ]
    for condition in sorted({r["condition"] for r in psm} - {"stateless"}):
        n, gain = _paired(psm, condition, "stateless")
        lines.append(f"| {condition} | {n} | {_gain(gain['sr'])} | {_gain(gain['spl'])} |")
    lines += [
        "",
        "Per task index along a sequence (SR % / SPL %): memory at work shows as a rise.",
        "",
    ]
    return lines + _psm_by_task(psm, plt, out)


def _psm_by_task(psm: list[dict], plt, out: Path) -> list[str]:
    """SR / SPL per task index along a sequence, per memory mode: a table and psm-by-task.png."""
    indices = sorted({r["task_index"] for r in psm})
    lines = [
        "| memory | " + " | ".join(f"task {i + 1}" for i in indices) + " |",
        "|---|" + "---|" * len(indices),
    ]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    groups = _grouped(psm, lambda r: r["condition"])
    for k, (memory, rows) in enumerate(groups):
        per = [metrics([r for r in rows if r["task_index"] == i]) for i in indices]
        cells = " | ".join(f"{100 * m['sr']:.0f} / {100 * m['spl']:.0f}" for m in per)
        lines.append(f"| {memory} | {cells} |")
        # Rows often tie (SR 100 for all): each condition a little aside, in its own marker
        # and line, so that none hides another.
        dodge = 0.08 * (k - (len(groups) - 1) / 2)
        for ax, key in zip(axes, ("sr", "spl"), strict=True):
            ax.plot(
                [i + 1 + dodge for i in indices],
                [100 * m[key] for m in per],
                "os^dv"[k % 5],
                linestyle=("-", "--", ":", "-.")[k % 4],
                label=memory,
            )
    for ax, key in zip(axes, ("SR %", "SPL %"), strict=True):
        _percent_axes(ax, "task index in the sequence", key)
    _save(plt, fig, out / "psm-by-task.png")
    return lines + ["", "![SR and SPL per task index](psm-by-task.png)", ""]


def _memory_size_section(records: list[dict], plt, out: Path) -> list[str]:
    """Fig. 3: the held-out tasks per number of prior tasks in memory, a table and
    memory-size.png."""
    sizes = [r for r in records if r["memory"] == "read-only"]
    if not sizes:
        return []
    lines = [
        "## Memory size (Fig. 3)",
        "",
        "Held-out tasks, read-only, on a map prefilled with the observations of N prior tasks.",
        "",
    ]
    groups = sorted(_grouped(sizes, lambda r: r["memory_tasks"]), key=lambda g: g[0])
    lines += _table([(f"N = {n}", rows) for n, rows in groups], "prior tasks")
    fig, ax = plt.subplots(figsize=(5, 3.5))
    xs = [n for n, _ in groups]
    for key, label in (("sr", "SR"), ("spl", "SPL")):
        values = [100 * metrics(rows)[key] for _, rows in groups]
        cis = [bootstrap(rows)[key] for _, rows in groups]
        low = [v - 100 * c[0] for v, c in zip(values, cis, strict=True)]
        high = [100 * c[1] - v for v, c in zip(values, cis, strict=True)]
        ax.errorbar(xs, values, yerr=[low, high], marker="o", capsize=3, label=label)
    _percent_axes(ax, "prior tasks in memory (N)", "%")
    _save(plt, fig, out / "memory-size.png")
    return lines + ["", "![SR and SPL against memory size](memory-size.png)", ""]


def _multi_agent_section(multi: list[dict]) -> list[str]:
    """Table 2: agents at once against one map."""
    if not multi:
        return []
    return [
        "## Multiple agents (Table 2)",
        "",
        "Agents at once against one map, tasks in synchronized batches, memory kept across "
        "batches.",
        "",
        *_table(_grouped(multi, lambda r: r["condition"]), "agents"),
        "",
    ]


def _ablation_section(ablation: list[dict]) -> list[str]:
    """Table 3: update rule, strategy and memory, and what BLOS gains over the base strategy."""
    if not ablation:
        return []
    return [
        "## Ablation (Table 3)",
        "",
        "Update rule / strategy / memory.",
        "",
        *_table(_grouped(ablation, lambda r: r["condition"]), "rule / strategy / memory"),
        "",
        *_blos_gains(ablation, "rule / memory / perception"),
        "",
    ]


def _blos_section(blos: list[dict]) -> list[str]:
    """The scenarios built for BLOS: BLOS against the base strategy on the same scenarios."""
    if not blos:
        return []
    return [
        "## BLOS scenarios",
        "",
        "Scenarios built for beyond-line-of-sight navigation: each starts facing its goal "
        "7-14 m away across a room or through a doorway, on a map of its own that holds the "
        "goal's points (an earlier robot's report) and none of the floor to it; BLOS against "
        "the base strategy on the same scenarios.",
        "",
        *_table(_grouped(blos, lambda r: r["condition"]), "strategy"),
        "",
        *_blos_gains(blos, "rule / memory / perception"),
        "",
    ]


def _gamma_section(gamma: list[dict]) -> list[str]:
    """Table 4's design: gamma x perception preset."""
    if not gamma:
        return []
    return [
        "## Gamma and perception (Table 4's design)",
        "",
        *_table(_grouped(gamma, lambda r: r["condition"]), "gamma / perception"),
        "",
    ]


def _dynamic_section(dynamic: list[dict]) -> list[str]:
    """The changing houses: SR, SPL and stale goal visits, then the tasks whose goal had just
    moved."""
    if not dynamic:
        return []
    lines = [
        "## Changing houses (dynamic)",
        "",
        "Task sequences in houses that change between tasks (objects moved, removed and "
        "added; a goal asked again after its instances moved). A stale goal visit: the agent "
        "arrived where its memory put the goal and did not see it there (moved, removed, or a "
        "false detection), and searched on. `map free space` is what the server says the maps had.",
        "",
    ]
    lines += _dynamic_table(_grouped(dynamic, lambda r: r["condition"]))
    moved = [r for r in dynamic if r["goal_moved"]]
    if moved:
        lines += ["", "Only the tasks whose goal had just moved (or lost an instance):", ""]
        lines += _dynamic_table(_grouped(moved, lambda r: r["condition"]))
    return lines + [""]
