"""`tcsm eval`'s report: `<out>/report.md` (tables in the paper's layout, SR / SPL / SuccSPL in
percent with bootstrap 95% confidence intervals over episodes), `<out>/episodes.csv` and the plots
`<out>/*.png`, from every record in the results database.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from sqlite_utils import Database

from tcsm.agent.experiments import EXPERIMENTS, SIZES, units
from tcsm.agent.results import load_records, load_runs, write_csv
from tcsm.agent.stats import bootstrap, bootstrap_mean, metrics


def _cell(value: float, interval: tuple[float, float]) -> str:
    if math.isnan(value):
        return "-"
    return f"{100 * value:.1f} [{100 * interval[0]:.0f}, {100 * interval[1]:.0f}]"


def _table(groups: list[tuple[str, list[dict]]], first: str) -> list[str]:
    lines = [f"| {first} | episodes | SR % [95% CI] | SPL % [95% CI] | SuccSPL % [95% CI] |",
             "|---|---|---|---|---|"]
    for name, rows in groups:
        m, ci = metrics(rows), bootstrap(rows)
        lines.append(f"| {name} | {m['episodes']} | {_cell(m['sr'], ci['sr'])} | {_cell(m['spl'], ci['spl'])} | "
                     f"{_cell(m['succ_spl'], ci['succ_spl'])} |")
    return lines


def _dynamic_table(groups: list[tuple[str, list[dict]]]) -> list[str]:
    lines = ["| memory / free space | map free space | episodes | SR % [95% CI] | SPL % [95% CI] | "
             "stale goal visits per episode [95% CI] | episodes with one |", "|---|---|---|---|---|---|---|"]
    for name, rows in groups:
        m, ci = metrics(rows), bootstrap(rows)
        stale = [r["stale_goal_visits"] or 0 for r in rows]
        low, high = bootstrap_mean(stale)
        maps = ", ".join(sorted({r["free_space"] or "off" for r in rows}))
        lines.append(f"| {name} | {maps} | {m['episodes']} | {_cell(m['sr'], ci['sr'])} | "
                     f"{_cell(m['spl'], ci['spl'])} | {sum(stale) / len(stale):.2f} [{low:.2f}, {high:.2f}] | "
                     f"{sum(1 for v in stale if v)} |")
    return lines


def _grouped(records: list[dict], key) -> list[tuple[str, list[dict]]]:
    """Records by key, in the order the experiment defines its conditions (then any others)."""
    groups: dict[str, list[dict]] = {}
    for r in records:
        groups.setdefault(key(r), []).append(r)
    order: dict[str, int] = {}
    for name in ("stateless", "persistent", "persistent / off", *(u.condition for e in EXPERIMENTS for u in units(e, SIZES["full"]))):
        order.setdefault(name, len(order))  # a name's first place: "stateless" recurs in later experiments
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
    lines = ["# tcsm eval report", ""]
    for run in load_runs(db):
        c = json.loads(run["config"])
        lines.append(f"- run {run['run_id']}, {run['started']}, tcsm {run['code_version']}: `{c['command']}`")
    lines += ["", "SR, SPL and SuccSPL in percent; brackets: bootstrap 95% confidence intervals over episodes. "
              "SuccSPL is the SPL of the successful episodes (SPL / SR).", ""]
    by_experiment = {e: [r for r in records if r["experiment"] == e] for e in EXPERIMENTS}

    psm = by_experiment["psm"]
    if psm:
        lines += ["## Persistent shared memory (Table 1)", ""]
        lines += _table(_grouped(psm, lambda r: r["condition"]), "memory")
        lines += ["", "Per task index along a sequence (SR % / SPL %): memory at work shows as a rise.", ""]
        indices = sorted({r["task_index"] for r in psm})
        lines.append("| memory | " + " | ".join(f"task {i + 1}" for i in indices) + " |")
        lines.append("|---|" + "---|" * len(indices))
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for memory, rows in _grouped(psm, lambda r: r["condition"]):
            per = [metrics([r for r in rows if r["task_index"] == i]) for i in indices]
            lines.append(f"| {memory} | " + " | ".join(f"{100 * m['sr']:.0f} / {100 * m['spl']:.0f}" for m in per) + " |")
            for ax, key in zip(axes, ("sr", "spl"), strict=True):
                ax.plot([i + 1 for i in indices], [100 * m[key] for m in per], "o-", label=memory)
        for ax, key in zip(axes, ("SR %", "SPL %"), strict=True):
            _percent_axes(ax, "task index in the sequence", key)
        _save(plt, fig, out / "psm-by-task.png")
        lines += ["", "![SR and SPL per task index](psm-by-task.png)", ""]

    sizes = [r for r in by_experiment["memory-size"] if r["memory"] == "read-only"]
    if sizes:
        lines += ["## Memory size (Fig. 3)", "",
                  "Held-out tasks, read-only, on a map prefilled with the observations of N prior tasks.", ""]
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
        lines += ["", "![SR and SPL against memory size](memory-size.png)", ""]

    multi = by_experiment["multi-agent"]
    if multi:
        lines += ["## Multiple agents (Table 2)", "",
                  "Agents at once against one map, tasks in synchronized batches, memory kept across batches.", ""]
        lines += _table(_grouped(multi, lambda r: r["condition"]), "agents")
        lines.append("")

    ablation = by_experiment["ablation"]
    if ablation:
        lines += ["## Ablation (Table 3)", "", "Update rule / strategy / memory.", ""]
        lines += _table(_grouped(ablation, lambda r: r["condition"]), "rule / strategy / memory")
        lines.append("")

    gamma = by_experiment["gamma"]
    if gamma:
        lines += ["## Gamma and perception (Table 4's design)", ""]
        lines += _table(_grouped(gamma, lambda r: r["condition"]), "gamma / perception")
        lines.append("")

    dynamic = by_experiment["dynamic"]
    if dynamic:
        lines += ["## Changing houses (dynamic)", "",
                  "Task sequences in houses that change between tasks (objects moved, removed and added; a goal "
                  "asked again after its instances moved). A stale goal visit: the agent arrived where its "
                  "memory put the goal and did not see it there (moved, removed, or a false detection), and "
                  "searched on. `map free space` is what the server says the maps had.", ""]
        lines += _dynamic_table(_grouped(dynamic, lambda r: r["condition"]))
        moved = [r for r in dynamic if r["goal_moved"]]
        if moved:
            lines += ["", "Only the tasks whose goal had just moved (or lost an instance):", ""]
            lines += _dynamic_table(_grouped(moved, lambda r: r["condition"]))
        lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
