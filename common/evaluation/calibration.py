"""`tandem calibration`: is the discriminator's confidence worth stopping on, whoever explores?

An episode ends when the discriminator's largest class probability exceeds the threshold (0.98),
so the success rate can be no better than its accuracy on the grids where it says so. This
module measures that on held-out episodes: each explorer named drives the discriminator through
`tandem eval`'s own paired trials (the same loop, stop rule and seeds), every grid it judges is
kept with the true label, and over those grids it reports

- accuracy, and the accuracy and share of grids whose confidence is at or above the threshold;
- the expected calibration error (ECE): the mean over equal-width confidence bins of
  |accuracy - mean confidence|, weighted by the bins' share of grids;
- a reliability diagram (accuracy against confidence per bin) for every explorer, as a PNG.

Running explorers other than the one the discriminator was trained with (`edge`, `not-go-back`,
`random`) says whether it recognises grids from wherever the finger went, not only its own
explorer's. Trials use a seed apart from the evaluation tables' (seed 0) by default, so that these
episodes are not the ones reported there.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from common.evaluation.trials import EvalSpec, evaluate

DEFAULT_BINS = 15


def calibration_summary(probabilities: np.ndarray, labels: np.ndarray, threshold: float = 0.98,
                        bins: int = DEFAULT_BINS) -> dict:
    """Figures of one set of judged grids: `probabilities` (M, N), `labels` (M,)."""
    probabilities = np.asarray(probabilities, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    if probabilities.ndim != 2 or len(probabilities) != len(labels) or len(labels) == 0:
        raise ValueError(f"need (M, N) probabilities and M labels, M >= 1; got {probabilities.shape}, {labels.shape}")
    confidence = probabilities.max(axis=1)
    correct = probabilities.argmax(axis=1) == labels
    confident = confidence >= threshold
    # Bin i holds confidences in [i/bins, (i+1)/bins); a confidence of 1 goes in the last bin.
    which = np.minimum((confidence * bins).astype(np.int64), bins - 1)
    counts = np.bincount(which, minlength=bins)
    accuracy_sum = np.bincount(which, weights=correct.astype(np.float64), minlength=bins)
    confidence_sum = np.bincount(which, weights=confidence, minlength=bins)
    filled = counts > 0
    bin_accuracy = np.where(filled, accuracy_sum / np.maximum(counts, 1), np.nan)
    bin_confidence = np.where(filled, confidence_sum / np.maximum(counts, 1), np.nan)
    ece = float(np.sum(np.abs(accuracy_sum - confidence_sum)) / len(labels))
    return {
        "grids": int(len(labels)),
        "accuracy": float(correct.mean()),
        "mean_confidence": float(confidence.mean()),
        "ece": ece,
        "threshold": threshold,
        "confident_share": float(confident.mean()),
        "confident_grids": int(confident.sum()),
        "confident_accuracy": float(correct[confident].mean()) if confident.any() else float("nan"),
        "bins": {
            "edges": np.linspace(0.0, 1.0, bins + 1).tolist(),
            "counts": counts.tolist(),
            "accuracy": [None if np.isnan(v) else float(v) for v in bin_accuracy],
            "confidence": [None if np.isnan(v) else float(v) for v in bin_confidence],
        },
    }


def rescaled(probabilities: np.ndarray, temperature: float) -> np.ndarray:
    """The probabilities a temperature `temperature` gives: softmax(log p / T), row by row (the
    softmax of logits / T, as log p differs from the logits by a constant per row)."""
    logits = np.log(np.clip(np.asarray(probabilities, dtype=np.float64), 1e-300, None)) / float(temperature)
    logits -= logits.max(axis=1, keepdims=True)
    weights = np.exp(logits)
    return weights / weights.sum(axis=1, keepdims=True)


def fit_temperature(probabilities: np.ndarray, labels: np.ndarray, low: float = 0.2, high: float = 20.0) -> float:
    """The temperature T in [low, high] that minimises the negative log-likelihood of `labels`
    under softmax(log p / T): temperature scaling (Guo et al., 2017), one parameter fitted on
    held-out grids, which leaves every prediction as it was and changes only how sure it is.
    The NLL is convex in 1/T, so a golden-section search over 1/T finds the minimum."""
    probabilities = np.asarray(probabilities, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    if probabilities.ndim != 2 or len(probabilities) != len(labels) or len(labels) == 0:
        raise ValueError(f"need (M, N) probabilities and M labels, M >= 1; got {probabilities.shape}, {labels.shape}")
    if not 0 < low < high:
        raise ValueError(f"need 0 < low < high, got {low}, {high}")
    log_p = np.log(np.clip(probabilities, 1e-300, None))
    rows = np.arange(len(labels))

    def nll(beta: float) -> float:
        z = beta * log_p
        top = z.max(axis=1)
        return float(np.mean(top + np.log(np.exp(z - top[:, None]).sum(axis=1)) - z[rows, labels]))

    a, b = 1.0 / high, 1.0 / low
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = nll(c), nll(d)
    for _ in range(80):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = nll(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = nll(d)
    return float(2.0 / (a + b))


def judged_grids(spec: EvalSpec) -> tuple[np.ndarray, np.ndarray, dict]:
    """Run `spec`'s trials keeping every judgement: (probabilities (M, N), labels (M,), the
    trials' own summary without them)."""
    summary = evaluate(dataclasses.replace(spec, keep_judgements=True))
    kept = summary.pop("_judgements")
    summary.pop("_final_grids", None)
    probabilities = np.concatenate([judgements for _, judgements in kept])
    labels = np.concatenate([np.full(len(judgements), label) for label, judgements in kept])
    return probabilities, labels, summary


def calibration_report(base: EvalSpec, explorers: list[str], bins: int = DEFAULT_BINS, out=print) -> dict:
    """For each explorer, the trials' Table I figures and the calibration of the judged grids."""
    report: dict = {"discriminator_checkpoint": base.discriminator_checkpoint, "noise": base.noise,
                    "sensor": base.sensor,
                    "seed": base.seed, "trials": base.trials, "threshold": base.threshold, "explorers": {}}
    for name in explorers:
        spec = dataclasses.replace(base, explorer=name,
                                   explorer_checkpoint=base.explorer_checkpoint if name == "ppo" else None)
        probabilities, labels, trials = judged_grids(spec)
        row = calibration_summary(probabilities, labels, threshold=base.threshold, bins=bins)
        row["episodes"] = {key: trials[key] for key in ("trials", "success_rate", "actions_mean", "actions_std",
                                                        "explored_mean")}
        row["_grids"] = (probabilities, labels)  # for fit_temperature; not written to JSON
        report["explorers"][name] = row
        if out is not None:
            out(f"{name}: {row['grids']} grids, accuracy {row['accuracy']:.3f}, ECE {row['ece']:.3f}, "
                f"confidence >= {base.threshold}: {row['confident_share']:.3f} of grids with accuracy "
                f"{row['confident_accuracy']:.3f}; episodes: success {trials['success_rate']:.3f}, "
                f"{trials['actions_mean']:.1f} actions")
    return report


def markdown_table(report: dict) -> str:
    threshold = report["threshold"]
    lines = [f"| explorer | judged grids | accuracy | ECE | share with confidence >= {threshold} | "
             f"accuracy there | episode success | #actions |", "|---|---|---|---|---|---|---|---|"]
    for name, row in report["explorers"].items():
        episodes = row["episodes"]
        lines.append(f"| `{name}` | {row['grids']} | {row['accuracy']:.3f} | {row['ece']:.3f} | "
                     f"{row['confident_share']:.3f} | {row['confident_accuracy']:.3f} | "
                     f"{episodes['success_rate']:.3f} | {episodes['actions_mean']:.1f} ± {episodes['actions_std']:.1f} |")
    return "\n".join(lines)


def reliability_diagram(report: dict, path: Path) -> Path:
    """One reliability diagram per explorer, side by side: accuracy against confidence per bin
    beside the diagonal, and below it the share of grids in each bin (log scale), which says how
    much each point weighs in the ECE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["explorers"]
    figure, axes = plt.subplots(2, len(rows), figsize=(3.2 * len(rows), 5.6), height_ratios=(3, 1),
                                sharex=True, sharey="row", squeeze=False)
    for column, (name, row) in enumerate(rows.items()):
        diagram, counts = axes[0, column], axes[1, column]
        diagram.plot([0, 1], [0, 1], color="grey", linestyle=":")
        points = [(c, a) for c, a in zip(row["bins"]["confidence"], row["bins"]["accuracy"]) if c is not None]
        diagram.plot(*zip(*points), marker="o", markersize=3)
        diagram.axvline(report["threshold"], color="red", linewidth=0.8, linestyle="--")
        at_stop = row["confident_accuracy"]
        diagram.set_title(f"{name}\nECE {row['ece']:.3f}, accuracy at >= {report['threshold']:g}: "
                          + ("-" if at_stop != at_stop else f"{at_stop:.3f}"), fontsize=8)
        edges = np.array(row["bins"]["edges"])
        counts.step(edges[:-1], np.array(row["bins"]["counts"]) / row["grids"], where="post")
        counts.set_yscale("log")
        counts.set_xlabel("confidence")
    axes[0, 0].set_ylabel("accuracy")
    axes[1, 0].set_ylabel("share of grids")
    sensor = report.get("sensor", "nominal")
    figure.suptitle(f"reliability of the {Path(str(report['discriminator_checkpoint'])).parent.name or ''} "
                    f"discriminator, {report['noise'] * 100:g}% noise"
                    + ("" if sensor == "nominal" else f", sensor {sensor}")
                    + f", seed {report['seed']}, {report['trials']} episodes each", fontsize=9)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def write_report(report: dict, path: Path) -> None:
    """The report as JSON, without the judged grids themselves (keys starting with '_')."""
    public = {**report, "explorers": {name: {k: v for k, v in row.items() if not k.startswith("_")}
                                      for name, row in report["explorers"].items()}}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(public, indent=1))


def write_tempered(checkpoint: Path, out: Path, report: dict, fit_on: str, bins: int = DEFAULT_BINS) -> dict:
    """Fit a temperature on the grids `fit_on` judged in `report` and write `checkpoint`'s
    discriminator with it to `out`. The new temperature multiplies the checkpoint's own (the
    grids were judged at that one). Returns the fit and the same grids' figures before and after
    (the grids are the episodes' of the old temperature: a new one also moves where they stop)."""
    from common.nets.checkpoint import load_checkpoint, save_checkpoint  # torch: only to write a checkpoint

    if fit_on not in report["explorers"]:
        raise ValueError(f"no judged grids of '{fit_on}' in the report; explorers: {', '.join(report['explorers'])}")
    probabilities, labels = report["explorers"][fit_on]["_grids"]
    scale = fit_temperature(probabilities, labels)
    module, meta, _extra = load_checkpoint(checkpoint, kind="discriminator", map_location="cpu")
    old = meta.temperature
    meta.temperature = float(old * scale)
    meta.extra = {**meta.extra, "temperature_fitted_on": {
        "explorer": fit_on, "grids": int(len(labels)), "seed": report["seed"], "trials": report["trials"],
        "noise": report["noise"], "from_checkpoint": str(checkpoint)}}
    written = save_checkpoint(Path(out), module, meta)
    threshold = report["threshold"]
    return {"checkpoint": str(written), "fitted_on": fit_on, "old_temperature": old,
            "temperature": meta.temperature,
            "before": calibration_summary(probabilities, labels, threshold=threshold, bins=bins),
            "after": calibration_summary(rescaled(probabilities, scale), labels, threshold=threshold, bins=bins)}
