"""The paper's ablations on the demo data: label embedding, KL weight alpha, latent size n.

Each variant is a run (CVAE + heads) + prediction + BOP19 evaluation, made of ``cvampose`` commands (see
:mod:`cvampose.demo.pipeline`) so it resumes after a kill; the result is one column of a table in the paper's
format (rows AR_VSD, AR_MSSD, AR_MSPD, AR). The demo's dataset and crop store are reused, and so is the
demo's run for the variant that equals it (layerwise, alpha 0.1, n 256) when the epochs agree. Stage
records live in the demo's ``stages.json``, so whatever the demo finished is not redone.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from cvampose.demo.demo import METRIC_KEYS, DemoSettings, demo_stages, read_size_record
from cvampose.demo.pipeline import Stage, StageRunner
from cvampose.demo.sizes import QUICK
from cvampose.fileio import read_json, write_json, write_text
from cvampose.run.folder import Run


@dataclass(frozen=True)
class Variant:
    """One column of an ablation table: extra flags for `train cvae` and `train heads`."""

    label: str
    cvae_flags: tuple[str, ...] = ()
    heads_flags: tuple[str, ...] = ()
    heads_name: str = "heads"
    is_default: bool = False  # the configuration of the demo run


ABLATIONS: dict[str, list[Variant]] = {
    "label-embedding": [
        Variant("original CVAE", cvae_flags=("--label-embedding", "input")),
        Variant("MLPs without labels", heads_flags=("--no-labels", "--heads", "heads-nolabels"),
                heads_name="heads-nolabels", is_default=True),
        Variant("Ours", is_default=True),
    ],
    "alpha": [Variant(f"alpha={a}", cvae_flags=("--alpha", a), is_default=(a == "0.1")) for a in ("0", "0.1", "0.5", "1")],
    "pose-weight": [Variant("W=0 (two-stage, published)", cvae_flags=("--pose-weight", "0")),
                    Variant(f"W={DemoSettings().pose_weight():g} (demo)", is_default=True),
                    Variant(f"W={4 * DemoSettings().pose_weight():g}",
                            cvae_flags=("--pose-weight", f"{4 * DemoSettings().pose_weight():g}"))],
    "latent-dim": [Variant(f"n={n}", cvae_flags=("--latent-dim", n), is_default=(n == "256"))
                   for n in ("32", "64", "128", "256", "512", "1024")],
}


@dataclass
class AblationPlan:
    """Stages to run and, per variant, where its evaluation lands."""

    stages: list[Stage] = field(default_factory=list)
    evals: dict[str, Path] = field(default_factory=dict)


def plan_ablation(name: str, demo_dir: Path, epochs: int | None, settings: DemoSettings) -> AblationPlan:
    """The stages of ablation ``name``: the demo's data stages, then per variant train/predict/evaluate."""
    demo_epochs = settings.cvae_epochs()
    epochs = demo_epochs if epochs is None else epochs
    plan = AblationPlan()
    base_stages = demo_stages(demo_dir, settings)
    plan.stages += [s for s in base_stages if s.name in ("synth", "preprocess-train", "preprocess-test")]
    dataset, store = demo_dir / settings.dataset_name(), demo_dir / "store"
    detections = dataset / "detections" / "synth-detector_test.json"
    root = demo_dir / "ablations" / name
    outputs = Run(root)  # the ablation's folder keeps its results and evaluations as a run folder keeps its own
    torch_opts = ([] if settings.threads is None else ["--threads", str(settings.threads)]) + \
        ([] if settings.device is None else ["--device", settings.device])
    for variant in ABLATIONS[name]:
        slug = variant.label.replace(" ", "-").replace("=", "").lower()
        reuse_demo = variant.is_default and epochs == demo_epochs
        if reuse_demo and variant.heads_name == "heads":
            # exactly the demo's configuration: its own stages (skipped when the demo has run)
            plan.stages += [s for s in base_stages if s.name in ("train-cvae", "train-heads", "predict-cvam",
                                                                  "evaluate-cvam")]
            plan.evals[variant.label] = Run(demo_dir / "run").eval_path("cvam")
            continue
        if reuse_demo:
            run = Run(demo_dir / "run")  # the demo's CVAE, other heads
            plan.stages += [s for s in base_stages if s.name == "train-cvae"]
        else:
            # variants with the same CVAE flags (e.g. "Ours" and "MLPs without labels") share one CVAE run
            cvae_slug = "cvae-" + ("-".join(f.strip("-") for f in variant.cvae_flags) or "default")
            run = Run(root / cvae_slug)
            plan.stages.append(Stage(f"{name}/{cvae_slug}/train-cvae",
                                     ["train", "cvae", str(store), "--out", str(run.folder), "--recipe",
                                      settings.recipe, "--epochs", str(epochs), *variant.cvae_flags, *torch_opts],
                                     (run.cvae_weights_path, run.latents_path("train"))))
        plan.stages.append(Stage(f"{name}/{slug}/train-heads",
                                 ["train", "heads", str(run.folder), "--recipe", settings.recipe,
                                  *variant.heads_flags, *torch_opts], (run.heads_weights_path(variant.heads_name),)))
        csv = outputs.results_path(f"{slug}_{settings.dataset_name()}-test.csv")
        plan.stages.append(Stage(f"{name}/{slug}/predict",
                                 ["predict", str(run.folder), str(dataset), "--split", "test",
                                  "--detections", str(detections), "--out", str(csv), "--heads", variant.heads_name,
                                  *torch_opts],
                                 (csv,)))
        plan.evals[variant.label] = outputs.eval_path(slug)
        plan.stages.append(Stage(f"{name}/{slug}/evaluate",
                                 ["evaluate", str(dataset), str(csv), "--split", "test", "--out",
                                  str(plan.evals[variant.label])], (plan.evals[variant.label],)))
    # a stage shared by two variants (the demo's train-cvae) runs once
    seen: set[str] = set()
    plan.stages = [s for s in plan.stages if not (s.name in seen or seen.add(s.name))]
    return plan


def ablation_table(name: str, evals: dict[str, dict]) -> str:
    """A Markdown table in the paper's format: one column per variant, rows AR_VSD, AR_MSSD, AR_MSPD, AR."""
    labels = list(evals)
    lines = ["| " + " | ".join([name, *labels]) + " |", "|" + "---|" * (len(labels) + 1)]
    for key in ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR"):
        lines.append("| " + " | ".join([key] + [f"{evals[lbl][key]:.3f}" for lbl in labels]) + " |")
    return "\n".join(lines)


def _demo_size_settings(demo_dir: Path) -> DemoSettings:
    """The demo settings of the size the demo folder holds (``demo_size.json``; 1x for a new folder), so
    that the ablation reuses that demo's dataset and store rather than asking for another size's."""
    record = read_size_record(demo_dir)
    settings = DemoSettings.for_size(record["size"]) if record and record["size"] != QUICK else DemoSettings()
    return replace(settings, models=(record or {}).get("models"))  # a demo of the user's meshes: the same meshes


def run_ablation(name: str, demo_dir: str | Path, epochs: int | None = None, quick: bool = False,
                 threads: int | None = None, device: str | None = None) -> dict:
    """Run (or resume) ablation ``name``; write ``DEMO/ablations/NAME.md`` and ``.json``; return the numbers.
    ``threads`` / ``device`` go to the stages that compute with torch, as the demo's ``--threads`` / ``--device``
    (the demo's own stages are reused where the demo ran with the same ones)."""
    demo_dir = Path(demo_dir)
    settings = replace(DemoSettings.quick() if quick else _demo_size_settings(demo_dir), threads=threads,
                       device=device, models=(read_size_record(demo_dir) or {}).get("models"))
    plan = plan_ablation(name, demo_dir, epochs, settings)
    runner = StageRunner(demo_dir / "stages.json")  # shared with the demo: its finished stages are skipped
    seconds = runner.run_all(plan.stages)
    evals = {label: {k: read_json(p)[k] for k in METRIC_KEYS} for label, p in plan.evals.items()}
    used_epochs = settings.cvae_epochs() if epochs is None else epochs
    table = ablation_table(name, evals)
    header = (f"# Ablation: {name}\n\nDemo data, recipe {settings.recipe}, {used_epochs} CVAE epochs per variant"
              f" (the paper trains to convergence), BOP19 protocol.\n\n")
    write_text(demo_dir / "ablations" / f"{name}.md", header + table + "\n")
    result = {"ablation": name, "cvae_epochs": used_epochs, "variants": evals, "stage_seconds": seconds}
    write_json(demo_dir / "ablations" / f"{name}.json", result)
    return result
