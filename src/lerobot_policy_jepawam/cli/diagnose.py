"""`jepawam-diagnose`: the paper's five analyses of the frozen joint current-future target (appendix, "Transition
Information in the Joint Current-Future Target" and "Spatial Diagnostic of the Joint Target") on any LeRobotDataset,
with any V-JEPA 2.1 encoder the policy loads.

    jepawam-diagnose --dataset.repo_id=REPO [--dataset.root=DIR] --output_dir=DIR \\
        [--policy.vjepa_preset=vit_large] [--policy.vjepa_checkpoint=PATH_OR_URL | --policy.path=CHECKPOINT] \\
        [--camera=KEY] [--probes=gap,unseen_gap,residual,displacement,spatial] [--gap_seconds=0.4] [--seed=0] \\
        [--device=cuda]

It writes to --output_dir: `diagnostics.md` (each table beside the paper's numbers), `diagnostics.json` (every
number, the confusion matrices, R² per step), `gap_confusion.png` (rows: true gap, columns: predicted, a panel per
representation), `spatial.png` (frames, RGB change and r_p of a few held-out transitions) and `features/`, the
encoded representations, which a later run with the same encoder, dataset, camera, gap and seed reads back.
The protocol is in diagnostics/ (sampling.py: samples and splits; features.py: encoding modes; probes.py).
`--policy.path` names a trained jepa_wam checkpoint instead of an encoder: its own encoder is probed, and a section
"The policy's own prediction" (diagnostics/prediction.py) reports its transition head's Ŷ on the same transitions.
"""

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_policy_jepawam.cli.common import DatasetPath, fail, parse, saved_figure
from lerobot_policy_jepawam.diagnostics.probes import NEEDS_STATE, PROBES
from lerobot_policy_jepawam.diagnostics.sampling import PAPER_GAP_SECONDS
from lerobot_policy_jepawam.models.vjepa import OFFICIAL_CHECKPOINTS, VJEPA_PRESETS

STAND_IN = Path(__file__).parents[1] / "assets" / "vjepa2_1_fetch_96.pt"  # the quickstart's pretrained vit_tiny_96


@dataclass
class EncoderFlags:
    """The frozen V-JEPA 2.1 to probe, named by the policy's own flags, and loaded by the policy's code; or a trained
    policy, whose own encoder is probed and whose prediction is diagnosed."""

    vjepa_preset: str | None = None  # an architecture of models/vjepa.py's VJEPA_PRESETS; default: vit_large
    vjepa_checkpoint: str | None = None  # a .pt path or URL; default: the official checkpoint of vit_large/vit_giant
    # A trained jepa_wam checkpoint (a `pretrained_model` directory or hub id), instead of the two flags above
    path: str | None = None

    def __post_init__(self):
        if self.path is not None:
            if self.vjepa_preset is not None or self.vjepa_checkpoint is not None:
                raise ValueError(f"--policy.path={self.path} probes the checkpoint's own encoder, its target's: drop "
                                 "--policy.vjepa_preset and --policy.vjepa_checkpoint")
            return
        self.vjepa_preset = self.vjepa_preset or "vit_large"
        if self.vjepa_preset not in VJEPA_PRESETS:
            raise ValueError(f"--policy.vjepa_preset={self.vjepa_preset}: choose one of {sorted(VJEPA_PRESETS)}")
        if self.vjepa_checkpoint is None:
            if self.vjepa_preset not in OFFICIAL_CHECKPOINTS:
                raise ValueError(f"--policy.vjepa_preset={self.vjepa_preset} has no official weights: pass "
                                 f"--policy.vjepa_checkpoint=PATH, e.g. the stand-in {STAND_IN} (vit_tiny_96)")
            self.vjepa_checkpoint = OFFICIAL_CHECKPOINTS[self.vjepa_preset]


@dataclass
class DiagnoseConfig:
    """The paper's gap decoding, unseen-gap regression, trajectory-residual and endpoint-displacement probes and its
    spatial diagnostic, on a LeRobotDataset's frames through a frozen V-JEPA 2.1."""

    dataset: DatasetPath
    output_dir: Path  # reports, figures and the encoded features
    policy: EncoderFlags = field(default_factory=EncoderFlags)
    camera: str | None = None  # the camera to probe; default: the dataset's first (the paper's is the external one)
    probes: str = ",".join(PROBES)  # a comma list of gap, unseen_gap, residual, displacement, spatial
    # One gap step in seconds, at the dataset's fps; δ is five steps. The paper's is 10 frames at RoboTwin's 25 fps.
    gap_seconds: float = PAPER_GAP_SECONDS
    seed: int = 0  # draws the splits, the anchors, the transitions and the bootstrap resamples
    device: str | None = None  # the encoder's; default: cuda where there is one, else cpu

    def __post_init__(self):
        unknown = sorted(set(self.probe_list) - set(PROBES))
        if unknown or not self.probe_list:
            raise ValueError(f"--probes={self.probes}: choose a comma list from {','.join(PROBES)}")
        if self.gap_seconds <= 0:
            raise ValueError(f"--gap_seconds={self.gap_seconds}: a gap step must be positive, e.g. "
                             f"{PAPER_GAP_SECONDS} (the paper's)")

    @property
    def probe_list(self) -> list[str]:
        return [p.strip() for p in self.probes.split(",") if p.strip()]


def _camera(cfg: DiagnoseConfig, meta, policy) -> str:
    if not meta.camera_keys:
        fail(f"{meta.repo_id} has no camera: the probes encode frames")
    if policy is not None:  # every camera it sees, the probed one among them
        if missing := [key for key in policy.camera_keys if key not in meta.camera_keys]:
            fail(f"--policy.path={cfg.policy.path} sees cameras {', '.join(missing)}, which {meta.repo_id} lacks "
                 f"(it has {', '.join(meta.camera_keys)}): diagnose it on a dataset recorded with its cameras")
        if cfg.camera is None:
            return policy.camera_keys[0]
        if cfg.camera not in policy.camera_keys:
            fail(f"--camera={cfg.camera} is not a camera of the policy: choose one of {', '.join(policy.camera_keys)}")
    if cfg.camera is None:
        return meta.camera_keys[0]
    if cfg.camera not in meta.camera_keys:
        fail(f"--camera={cfg.camera} is not a camera of {meta.repo_id}: choose one of {', '.join(meta.camera_keys)}")
    return cfg.camera


def _design(cfg: DiagnoseConfig, meta):
    from lerobot_policy_jepawam.diagnostics.frames import episodes_of
    from lerobot_policy_jepawam.diagnostics.sampling import design, gap_frames, step_keeping_half

    episodes, step = episodes_of(meta), gap_frames(cfg.gap_seconds, meta.fps)
    try:
        return design(episodes, step, cfg.seed)
    except ValueError as err:
        half = step_keeping_half(episodes)
        fix = (f"a step of {half} frames keeps half of the episodes: pass --gap_seconds={half / meta.fps:.3g}"
               if half else "its episodes are too short for any gap step")
        fail(f"--gap_seconds={cfg.gap_seconds} is {step} frames at {meta.fps} fps: {err}; {fix}")


def _policy_config(cfg: DiagnoseConfig, meta):
    from lerobot.utils.constants import OBS_STATE

    from lerobot_policy_jepawam.diagnostics.prediction import load_config

    try:
        config = load_config(cfg.policy.path)
    except ValueError as err:
        fail(f"--policy.path={cfg.policy.path}: {err}")
    if OBS_STATE not in meta.features or tuple(meta.features[OBS_STATE]["shape"]) != (config.state_dim,):
        fail(f"--policy.path={cfg.policy.path} reads a {config.state_dim}-D `{OBS_STATE}`, which {meta.repo_id} does "
             "not hold: diagnose it on a dataset recorded with its robot")
    return config


def _encoder(flags: EncoderFlags, policy):
    from lerobot_policy_jepawam.models.vjepa import build_encoder, load_pretrained

    if policy is not None:
        from lerobot_policy_jepawam.diagnostics.prediction import checkpoint_encoder

        try:
            return checkpoint_encoder(policy, flags.path)
        except (OSError, RuntimeError) as err:  # no model.safetensors, or one of another encoder
            fail(f"--policy.path={flags.path}: its encoder could not be read ({err})")
    encoder = build_encoder(flags.vjepa_preset)
    try:
        load_pretrained(encoder, flags.vjepa_checkpoint)
    except (FileNotFoundError, ValueError, RuntimeError) as err:
        fail(f"--policy.vjepa_checkpoint={flags.vjepa_checkpoint}: {err}")
    return encoder


def confusion_figure(path: Path, result: dict) -> None:
    from lerobot_policy_jepawam.diagnostics.report import NAMES

    gaps = result["gaps_frames"]
    with saved_figure(path, figsize=(3.3 * len(NAMES), 3.6), ncols=len(NAMES)) as (_, axes):
        for ax, (name, label) in zip(axes, NAMES.items(), strict=True):
            counts = np.array(result[name]["confusion"], float)
            share = 100 * counts / np.maximum(counts.sum(1, keepdims=True), 1)
            ax.imshow(share, vmin=0, vmax=100, cmap="Blues")
            for (row, column), value in np.ndenumerate(share):
                ax.text(column, row, f"{value:.0f}", ha="center", va="center", fontsize=7,
                        color="white" if value > 50 else "black")
            ax.set(xticks=range(len(gaps)), yticks=range(len(gaps)), xticklabels=gaps, yticklabels=gaps,
                   xlabel="predicted gap (frames)", title=f"{label}: {result[name]['value']:.1f} %")
        axes[0].set_ylabel("true gap (frames)")


def spatial_figure(path: Path, features, grid: int) -> None:
    from lerobot_policy_jepawam.diagnostics.spatial import pearson

    rows = len(features.figure_transition)
    with saved_figure(path, figsize=(11, 2.8 * rows), nrows=rows, ncols=4, squeeze=False) as (_, axes):
        for row, transition in enumerate(features.figure_transition):
            k = np.searchsorted(features.spatial_transition, transition)
            change = features.rgb_change[k].reshape(grid, grid)
            residual = features.spatial_residual[k, 0].reshape(grid, grid)
            panels = [(features.figure_frames[row, 0], "O_t"), (features.figure_frames[row, 1], "O_t+δ"),
                      (change, "|RGB change| per patch"),
                      (residual, f"r_p vs static current (ρ = {pearson(residual.ravel(), change.ravel()):.2f})")]
            for ax, (image, title) in zip(axes[row], panels, strict=True):
                ax.imshow(image, cmap="magma" if image.ndim == 2 else None)
                ax.set(title=title, xticks=[], yticks=[])


def policy_prediction(cfg: DiagnoseConfig, config, dataset, design, frozen, camera: str, device: str,
                      states: np.ndarray) -> dict:
    """The section "The policy's own prediction": Ŷ of every transition, computed once and cached, and its analyses."""
    import torch

    from lerobot_policy_jepawam.diagnostics import bootstrap, features, prediction
    from lerobot_policy_jepawam.diagnostics.frames import CameraFrames, frame_tasks
    from lerobot_policy_jepawam.diagnostics.sampling import TEST
    from lerobot_policy_jepawam.policies.jepa_wam.precision import compute_dtype

    path, meta = cfg.policy.path, dataset.meta
    compute = str(compute_dtype(config, torch.device(device).type) or torch.float32).removeprefix("torch.")
    try:
        digest = prediction.weights_digest(path)
    except FileNotFoundError as err:
        fail(f"--policy.path={path}: {err}")
    description = prediction.settings(config, digest, compute, meta, camera, design, cfg.seed)
    file = features.path_for(cfg.output_dir, description)

    def make():
        policy, preprocessor = prediction.load_policy(config, path, device)
        readers = {key: CameraFrames(dataset, key) for key in config.camera_keys}
        return prediction.predict(policy, preprocessor, design, readers, camera, states, frame_tasks(dataset))

    own, reused = features.load_or_encode(file, description, make, prediction.PolicyFeatures)
    print(f"the policy's prediction {'read from' if reused else 'written to'} {file}")
    counts = bootstrap.resample_counts(int((design.split == TEST).sum()), cfg.seed)  # the frozen analyses' resamples
    return {"settings": {"path": str(path), "sha256": digest, "camera": camera, "camera_keys": list(config.camera_keys),
                         "future_offset": config.future_offset, "delta_frames": design.delta,
                         "transition_target": config.transition_target, "alignment": config.alignment,
                         "compute_dtype": compute, "training_data": prediction.training_data(path, meta, design),
                         "features": str(file)}} | prediction.analyse(own, frozen, design, states, counts)


def diagnose(cfg: DiagnoseConfig) -> dict:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import OBS_STATE

    from lerobot_policy_jepawam.diagnostics import bootstrap, features, report
    from lerobot_policy_jepawam.diagnostics.frames import CameraFrames, robot_states
    from lerobot_policy_jepawam.diagnostics.probes import analyse

    start = time.time()
    try:
        dataset = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root)
    except OSError as err:  # no local copy and no hub answer: a missing file, an offline hub, an unknown repo
        fail(f"--dataset.repo_id={cfg.dataset.repo_id} --dataset.root={cfg.dataset.root}: could not open the dataset "
             f"({err}); pass --dataset.root=DIR of a local copy, or the hub id of one to download")
    meta, probes = dataset.meta, cfg.probe_list
    policy = _policy_config(cfg, meta) if cfg.policy.path else None
    camera = _camera(cfg, meta, policy)
    if OBS_STATE not in meta.features and (needing := [p for p in probes if p in NEEDS_STATE]):
        fail(f"--probes: {', '.join(needing)} need `{OBS_STATE}`, which {meta.repo_id} lacks: pass "
             f"--probes={','.join(p for p in probes if p not in NEEDS_STATE) or 'gap'}")
    design = _design(cfg, meta)
    encoder = _encoder(cfg.policy, policy)
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    description = features.settings(encoder, meta, camera, design, cfg.seed)
    path = features.path_for(cfg.output_dir, description)
    found, reused = features.load_or_encode(
        path, description, lambda: features.encode(encoder, design, CameraFrames(dataset, camera), device))
    print(f"features {'read from' if reused else 'written to'} {path}")
    states = robot_states(dataset) if policy is not None or any(p in NEEDS_STATE for p in probes) else None
    settings = {"dataset": meta.repo_id, "root": str(meta.root), "camera": camera, "fps": meta.fps,
                "gap_seconds": cfg.gap_seconds, "gap_step_frames": design.step, "delta_frames": design.delta,
                "pool": "mean over patches", "seed": cfg.seed, "resamples": bootstrap.RESAMPLES,
                "encoder": {"preset": policy.vjepa_preset if policy else cfg.policy.vjepa_preset,
                            "checkpoint": (f"{cfg.policy.path} (the policy's own)" if policy
                                           else cfg.policy.vjepa_checkpoint),
                            "sha256": description["encoder_sha256"]},
                "samples": design.summary(), "left_out": design.left_out, "features": str(path)}
    results = {"settings": settings} | analyse(probes, found, design, states, cfg.seed)
    if policy is not None:
        results["prediction"] = policy_prediction(cfg, policy, dataset, design, found, camera, device, states)
    out = Path(cfg.output_dir)
    (out / "diagnostics.json").write_text(json.dumps(results, indent=2))
    (out / "diagnostics.md").write_text(report.markdown(results))
    if "gap" in results:
        confusion_figure(out / "gap_confusion.png", results["gap"])
    if "spatial" in results:
        spatial_figure(out / "spatial.png", found, encoder.spec.grid)
    print("\n" + (out / "diagnostics.md").read_text())
    print(f"{time.time() - start:.0f} s; diagnostics.md, diagnostics.json and figures in {out}")
    return results


def main() -> None:
    diagnose(parse(DiagnoseConfig))
