"""Train strategy predictors on a generated dataset; keep the best checkpoint by validation.

``python -m coco_core train --data data/<profile> --model coco --out models/<profile>``

The validation split is carved from the training split only, by sampler group (problems that
share a box set stay on one side, so validation never sees a training box set), seeded. Per
model kind, ``--out`` receives:

    <kind>.pt            best epoch by the primary validation metric (``load_predictor``)
    <kind>.last.pt       latest epoch with optimiser state: ``--resume`` continues from it
    <kind>.curve.csv     learning curve: epoch, train_loss, val_loss, val metrics, seconds
    <kind>.metrics.json  validation metrics, parameter count, wall time, seeds, threads

``--goal-input`` gives the CoCo CNN the goal (``goal_input=True``): train it so on data whose
goals vary (a profile with ``SamplerConfig.random_goal``, such as ``path-goal``); on such data
without it, the run warns that the model will be goal-blind.

Every file is written atomically after each epoch, so an interrupted run keeps its best
checkpoint. Defaults are sized for the paper profile (90k problems x 8 obstacles) on 2 cores:
the CoCo CNN stops at ``--max-minutes`` (default 28) with its learning rate annealed by then.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from coco_core.files import write_text_atomic
from coco_core.learn.checkpoint import STORAGE, from_checkpoint, read_checkpoint
from coco_core.learn.protocols import GroupRanker, kind_class, kinds, ranking_protocol
from coco_core.learn.train_loop import FitState
from coco_core.progress import progress
from coco_core.systems.base import Command
from coco_core.systems.free_flyer.data import (
    Dataset,
    concat_datasets,
    fingerprint,
    load_dataset,
    read_manifest,
)
from coco_core.systems.free_flyer.predictors import (
    AssignmentPredictor,
    PerObstaclePredictor,
    Predictor,
    TorchPredictor,
)

ORDER = ("coco", "fixed", "regression", "knn", "global")


def split_validation(
    data: Dataset, fraction: float, seed: int, group_size: int = 1
) -> tuple[Dataset, Dataset]:
    """(train, val): a seeded share ``fraction`` of the sampler groups goes to validation."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"--val-fraction must be in (0, 1), got {fraction}")
    groups = np.asarray(data.index) // max(1, group_size)
    uniq = np.unique(groups)
    if len(uniq) < 2:
        raise ValueError("need at least two problem groups to carve out a validation split")
    n_val = min(len(uniq) - 1, max(1, round(fraction * len(uniq))))
    val_groups = np.random.default_rng([seed, 1]).permutation(uniq)[:n_val]
    is_val = np.isin(groups, val_groups)
    return data.subset(np.flatnonzero(~is_val)), data.subset(np.flatnonzero(is_val))


def curve_csv(history: list[dict]) -> str:
    """The learning curve as CSV; columns in a fixed order (epoch, losses, metrics, seconds)."""
    keys = list(dict.fromkeys(k for row in history for k in row))
    first = [k for k in ("epoch", "train_loss", "val_loss") if k in keys]
    cols = first + [k for k in keys if k not in first and k != "seconds"] + ["seconds"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: _fmt(row.get(k)) for k in cols})
    return buf.getvalue()


def _fmt(value):
    return f"{value:.6g}" if isinstance(value, float) else value


def _finite(obj):
    """NaN -> None, so the metrics file is strict JSON."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def inference_ms(model: Predictor, data: Dataset, n: int = 100) -> float:
    """Median wall time (ms) of one scene's prediction: the online hot path."""
    times, per_obstacle = [], ranking_protocol(model) is GroupRanker
    for i in range(min(n, len(data))):
        scene = data.scene(i)
        t = time.perf_counter()
        if per_obstacle:
            model.group_log_probs(scene)
        else:
            model.candidates(scene, 3)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3) if times else math.nan


class Run:
    """One kind's training: files, progress bar and the hooks that keep them current."""

    def __init__(
        self, kind: str, out: Path, args: argparse.Namespace, n_steps: int, write_curve: bool = True
    ):
        self.kind, self.out, self.args, self.write_curve = kind, out, args, write_curve
        self.best_path = out / f"{kind}.pt"
        self.last_path = out / f"{kind}.last.pt"
        self.curve_path = out / f"{kind}.curve.csv"
        self.bar = progress(total=n_steps, desc=kind, unit="batch", disable=args.no_progress)
        self.loss_avg: float | None = None
        self.model: Predictor | None = None

    def on_batch(self, loss: float) -> None:
        self.loss_avg = loss if self.loss_avg is None else 0.98 * self.loss_avg + 0.02 * loss
        self.bar.update(1)
        if self.bar.n % 20 == 0:
            self.bar.set_postfix_str(f"loss {self.loss_avg:.4f}", refresh=False)

    def on_epoch(self, row: dict, is_best: bool, state: FitState) -> None:
        model = self.model
        if not isinstance(model, TorchPredictor):
            self.bar.update(1)  # one fit, no batches
        primary = f"val_{model.primary_metric}"
        loss = row.get("train_loss")
        shown = f"loss {loss:.4f} " if loss is not None and math.isfinite(loss) else ""  # KNN: no loss
        self.bar.set_postfix_str(f"{shown}{primary} {row[primary]:.4f}")
        if is_best:
            model.info["best"] = dict(row)
            model.save(self.best_path)
        if isinstance(model, TorchPredictor):
            model.save(self.last_path, training=state)
        if self.write_curve:
            write_text_atomic(self.curve_path, curve_csv(state.history))

    def close(self) -> None:
        self.bar.close()


def build_model(kind: str, train: Dataset, run: Run, args) -> tuple[Predictor, FitState | None]:
    """A fresh model, or the one in ``<kind>.last.pt`` with its fit state when resuming."""
    if args.resume and run.last_path.exists():
        ckpt = read_checkpoint(run.last_path)
        model = from_checkpoint(ckpt, train.config, str(run.last_path))
        if model.seed != args.seed:
            raise ValueError(f"{run.last_path} was trained with seed {model.seed}, not --seed {args.seed}")
        _check_goal_input(model, args, run.last_path)
        state = FitState(**ckpt["training"])
        print(f"{kind}: resuming after epoch {state.epoch}", file=sys.stderr)
        return model, state
    if args.init is not None:
        model = from_checkpoint(read_checkpoint(args.init), train.config, str(args.init))
        if not isinstance(model, PerObstaclePredictor) or model.kind != kind:
            raise ValueError(f"--init {args.init} holds a {model.kind} model, not {kind}")
        _check_goal_input(model, args, args.init)
        added = model.extend_classes(train)
        print(f"{kind}: warm start from {args.init}, {added} new classes", file=sys.stderr)
        return model, None
    hparams = json.loads(args.hparams).get(kind, {}) if args.hparams else {}
    if getattr(args, "goal_input", False) and "goal_input" in kind_class(STORAGE, kind).defaults:
        if hparams.get("goal_input", True) is not True:
            contra = json.dumps({kind: {"goal_input": hparams["goal_input"]}})
            raise ValueError(f"--goal-input contradicts --hparams {contra}: drop one")
        hparams = {**hparams, "goal_input": True}
    return kind_class(STORAGE, kind)(train.config, seed=args.seed, **hparams), None


def _check_goal_input(model: Predictor, args, source) -> None:
    """A resumed or warm-started model keeps its inputs: ``--goal-input`` must match them."""
    wanted = bool(getattr(args, "goal_input", False))
    if "goal_input" in model.defaults and model.takes_goal != wanted:
        has = "takes" if model.takes_goal else "does not take"
        fix = "pass --goal-input" if model.takes_goal else "drop --goal-input"
        raise ValueError(
            f"{source} holds a {model.kind} model that {has} the goal: {fix}, or train a new one"
        )


def train_one(kind: str, train: Dataset, val: Dataset, args: argparse.Namespace) -> dict:
    """Fit one kind, write its files, return its metrics."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    probe = kind_class(STORAGE, kind)(train.config, seed=args.seed)
    settings = probe.train_settings(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        max_seconds=None if args.max_minutes is None else 60.0 * args.max_minutes,
    )
    steps = settings.epochs * math.ceil(probe.n_samples(train) / settings.batch_size)
    previous = refit_metrics(out, kind, args)
    run = Run(kind, out, args, steps if isinstance(probe, TorchPredictor) else 1, previous is None)
    model, resume = build_model(kind, train, run, args)
    run.model = model
    if resume is not None:
        run.bar.update(min(resume.step, steps))
    try:
        state = model.fit(train, val, settings, on_batch=run.on_batch, on_epoch=run.on_epoch, resume=resume)
    finally:
        run.close()
    metrics = summarise(model, state, train, val, args, settings)
    if previous is not None:
        if same_outcome(previous, _finite(metrics)):
            print(
                f"{kind}: refit (its checkpoint is not kept); the scores equal {kind}.metrics.json, "
                "which is left as it is",
                file=sys.stderr,
            )
            return metrics
        print(f"{kind}: the refit differs from {kind}.metrics.json; rewriting it", file=sys.stderr)
        write_text_atomic(run.curve_path, curve_csv(state.history))
    write_text_atomic(out / f"{kind}.metrics.json", json.dumps(_finite(metrics), indent=1) + "\n")
    return metrics


#: metrics that are wall-clock measurements: a refit re-measures them, nothing else may change
MEASURED = ("train_seconds", "inference_ms_per_scene")


def refit_metrics(out: Path, kind: str, args: argparse.Namespace) -> dict | None:
    """The metrics of a finished ``kind`` run on this dataset with these arguments whose
    checkpoint is absent (KNN's, which stores the training set, is not committed), else None."""
    metrics, ckpt = Path(out) / f"{kind}.metrics.json", Path(out) / f"{kind}.pt"
    if ckpt.exists() or not metrics.exists():
        return None
    m = json.loads(metrics.read_text())
    same = m.get("data_fingerprint") == data_fingerprint(args) and m.get("train_args") == train_args(args)
    return m if same else None


def same_outcome(old: dict, new: dict) -> bool:
    """Whether two metrics files agree on everything but the wall-clock measurements."""
    drop = set(MEASURED)
    return {k: v for k, v in old.items() if k not in drop} == {k: v for k, v in new.items() if k not in drop}


def summarise(model: Predictor, state: FitState, train: Dataset, val: Dataset, args, settings) -> dict:
    """The metrics file: the best model's validation scores and what produced them."""
    scores = model.evaluate(val)
    metrics = {
        "kind": model.kind,
        "data": str(args.data),
        "n_train": len(train),
        "n_val": len(val),
        "n_obstacles": model.n_obstacles,
        "n_classes": model.info.get("n_classes"),
        "primary_metric": model.primary_metric,
        **{f"val_{k}": v for k, v in scores.items()},
        "n_parameters": model.n_parameters(),
        "train_seconds": state.elapsed,
        "epochs": state.epoch,
        "best_epoch": state.best_epoch,
        "stopped_by": state.stopped_by,
        "seed": args.seed,
        "split": {"val_fraction": args.val_fraction, "seed": [args.seed, 1], "by": "sampler group"},
        "threads": torch.get_num_threads(),
        "train_settings": settings.to_dict(),
        "hparams": model.hparams,
        "info": {k: v for k, v in model.info.items() if k not in ("best", "train_settings")},
        "inference_ms_per_scene": inference_ms(model, val),
        "checkpoint": str(Path(args.out) / f"{model.kind}.pt"),
        "data_fingerprint": data_fingerprint(args),
        **({"mix": args.mix} if getattr(args, "extra", None) else {}),
        **({"init": str(args.init)} if getattr(args, "init", None) else {}),
        "train_args": train_args(args),
    }
    if isinstance(model, AssignmentPredictor):  # exact MICP assignment among the first candidates
        metrics.update({f"val_candidates_{k}": v for k, v in model.hit_rates(val, 3).items()})
    return metrics


def train_args(args: argparse.Namespace) -> dict:
    """The arguments that change what a training run produces."""
    keys = ("epochs", "batch_size", "lr", "max_minutes", "seed", "val_fraction", "limit", "hparams")
    out = {k: getattr(args, k) for k in keys}
    if getattr(args, "init", None):
        out["init"] = str(args.init)
    if getattr(args, "goal_input", False):  # only when given: older runs' arguments stay equal
        out["goal_input"] = True
    return out


def data_fingerprint(args: argparse.Namespace) -> str:
    """The training data's fingerprint: the dataset's, or that of all of them with --extra."""
    roots = [args.data, *(getattr(args, "extra", None) or [])]
    if len(roots) == 1:
        return fingerprint(args.data)
    payload = json.dumps([fingerprint(r) for r in roots])
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def load_training(args: argparse.Namespace) -> tuple[Dataset, Dataset]:
    """(train, val) from --data and every --extra dataset, each split by its own sampler
    groups; ``args.mix`` records what each part gave, ``args.random_goal_data`` the datasets
    whose sampler draws random goals."""
    trains, vals, args.mix, args.random_goal_data = [], [], [], []
    for root in [args.data, *(args.extra or [])]:
        data = load_dataset(root, "train")
        if args.limit is not None:
            data = data.subset(np.arange(min(args.limit, len(data))))
        manifest = read_manifest(root)
        group_size = manifest.get("sampler", {}).get("group_size", 1)
        if manifest.get("sampler", {}).get("random_goal", False):
            args.random_goal_data.append(str(root))
        train, val = split_validation(data, args.val_fraction, args.seed, group_size)
        trains.append(train)
        vals.append(val)
        args.mix.append(
            {
                "data": str(root),
                "source": manifest.get("source", "sampled"),
                "round": manifest.get("round", 0),
                "sampler_mix": manifest.get("mix"),
                "n_train": len(train),
                "n_val": len(val),
                "fingerprint": fingerprint(root),
            }
        )
    return concat_datasets(trains), concat_datasets(vals)


def trained_on(out: Path, kind: str, args: argparse.Namespace) -> bool:
    """Whether ``out`` holds a finished ``kind`` model trained on exactly this dataset with
    these arguments."""
    metrics, ckpt = Path(out) / f"{kind}.metrics.json", Path(out) / f"{kind}.pt"
    if not (metrics.exists() and ckpt.exists()):
        return False
    m = json.loads(metrics.read_text())
    return m.get("data_fingerprint") == data_fingerprint(args) and m.get("train_args") == train_args(args)


def add_arguments(ap) -> None:
    """The free-flyer's training arguments (beside the shared ``--data``, ``--out``)."""
    ap.add_argument(
        "--model", choices=[*ORDER, "all"], default="coco", help="the kind to train (default coco)"
    )
    ap.add_argument(
        "--epochs", type=int, default=None, help="default: per kind (see models.*.train_defaults)"
    )
    ap.add_argument("--batch-size", type=int, default=None, help="default: per kind")
    ap.add_argument("--lr", type=float, default=None, help="default: per kind")
    ap.add_argument("--max-minutes", type=float, default=28.0, help="wall-clock cap per model (0: none)")
    ap.add_argument("--seed", type=int, default=0, help="model init, shuffling and validation split")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (batches render in a 2nd)")
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--limit", type=int, default=None, help="use only the first N training problems")
    ap.add_argument(
        "--hparams", default=None, help='JSON per kind, e.g. \'{"global": {"max_classes": 5000}}\''
    )
    ap.add_argument(
        "--extra",
        type=Path,
        action="append",
        default=[],
        help="another dataset whose train split is added (repeatable; same config)",
    )
    ap.add_argument(
        "--init",
        type=Path,
        default=None,
        help="warm start from this CoCo checkpoint (classes it lacks are appended)",
    )
    ap.add_argument(
        "--goal-input",
        action="store_true",
        help="the coco CNN takes the goal (goal_input=True): for data with random goals",
    )
    ap.add_argument("--resume", action="store_true", help="continue from <kind>.last.pt where present")
    ap.add_argument(
        "--skip-existing",
        action="store_true",
        help="skip a kind whose checkpoint and metrics were trained on this very dataset",
    )
    ap.add_argument("--no-progress", action="store_true")


def check_args(args: argparse.Namespace) -> argparse.Namespace:
    """The parsed arguments checked (ValueError saying what to fix); ``--max-minutes 0`` -> None."""
    for name in ("data", "out"):
        if getattr(args, name, None) is None:
            raise ValueError(f"the free-flyer's training needs --{name} (data/<profile>, models/<profile>)")
    for name, ok, want in (
        ("epochs", args.epochs is None or args.epochs >= 1, "an integer >= 1"),
        ("batch-size", args.batch_size is None or args.batch_size >= 1, "an integer >= 1"),
        ("lr", args.lr is None or (math.isfinite(args.lr) and args.lr > 0), "a positive number"),
        ("threads", args.threads >= 1, "an integer >= 1"),
        ("val-fraction", 0 <= args.val_fraction < 1, "in [0, 1)"),
        ("limit", args.limit is None or args.limit >= 1, "an integer >= 1"),
        ("max-minutes", math.isfinite(args.max_minutes), "a finite number (0: no cap)"),
    ):
        if not ok:
            raise ValueError(f"--{name} must be {want}, got {getattr(args, name.replace('-', '_'))}")
    if args.hparams is not None:
        _check_hparams(args.hparams)
    if getattr(args, "goal_input", False) and args.model not in ("coco", "all"):
        raise ValueError(
            f"--goal-input: only the coco CNN takes the goal, not {args.model}; pass --model coco"
        )
    if args.max_minutes is not None and args.max_minutes <= 0:
        args.max_minutes = None
    return args


def _check_hparams(text: str) -> None:
    """--hparams must be a JSON object {kind: {name: value}} of known kinds and names."""
    example = '\'{"global": {"max_classes": 5000}}\''
    try:
        hp = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--hparams is not valid JSON ({exc}); expected e.g. {example}") from None
    if not isinstance(hp, dict) or not all(isinstance(v, dict) for v in hp.values()):
        raise ValueError(f"--hparams must be a JSON object of kind -> object, e.g. {example}; got {text}")
    for kind, values in hp.items():
        known_kinds = kinds(STORAGE)
        if kind not in known_kinds:
            raise ValueError(f"--hparams: unknown kind {kind!r}; choose from {sorted(known_kinds)}")
        unknown = sorted(set(values) - set(known_kinds[kind].defaults))
        if unknown:
            known = sorted(known_kinds[kind].defaults)
            raise ValueError(f"--hparams: {kind} has no hyperparameters {unknown}; known: {known}")


def warn_goal_blind(args: argparse.Namespace, kinds: tuple[str, ...]) -> list[str]:
    """Warn (stderr) for each kind that will be goal-blind although the training data's goals
    vary (a manifest's ``sampler.random_goal``); returns those kinds."""
    random = getattr(args, "random_goal_data", [])
    if not random:
        return []
    blind = [k for k in kinds if not (args.goal_input and "goal_input" in kind_class(STORAGE, k).defaults)]
    for kind in blind:
        fix = "pass --goal-input" if kind == "coco" else "only the coco CNN takes the goal (--goal-input)"
        print(
            f"warning: {', '.join(random)} draws its goals over the table (sampler random_goal: true), "
            f"but the {kind} model will be goal-blind: the goal is not one of its inputs, so it predicts "
            f"the same strategies whatever the goal; {fix}",
            file=sys.stderr,
        )
    return blind


def run(system, args: argparse.Namespace) -> int:
    """Train the ``--model`` kinds (``python -m coco_core train``, the free-flyer's)."""
    args = check_args(args)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    train, val = load_training(args)
    names = " + ".join(str(r) for r in [args.data, *args.extra])
    print(f"{names}: {len(train)} training / {len(val)} validation problems", file=sys.stderr)
    kinds = ORDER if args.model == "all" else (args.model,)
    warn_goal_blind(args, kinds)
    try:
        for kind in kinds:
            if args.skip_existing and trained_on(args.out, kind, args):
                print(f"{kind}: checkpoint for this dataset exists in {args.out}, skipped", file=sys.stderr)
                continue
            m = train_one(kind, train, val, args)
            scores = ", ".join(  # KNN has no loss: NaN scores are not printed
                f"{k} {m[k]:.4f}"
                for k in m
                if k.startswith("val_") and isinstance(m[k], float) and math.isfinite(m[k])
            )
            print(
                f"{kind}: {scores}; {m['n_parameters']} parameters, {m['train_seconds']:.0f} s",
                file=sys.stderr,
            )
    except KeyboardInterrupt:
        print(f"interrupted; the best checkpoints so far are in {args.out}", file=sys.stderr)
        return 130
    return 0


#: ``python -m coco_core train`` for the free-flyer
TRAIN = Command(add_arguments, run, "the CNN (coco) and the baselines, one folder of checkpoints")
