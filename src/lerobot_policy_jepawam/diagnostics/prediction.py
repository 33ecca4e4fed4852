"""The trained policy's own prediction Ŷ = G_phi(Q_t^wm) on the design's transitions (`jepawam-diagnose
--policy.path=CHECKPOINT`): does the policy anticipate the transition, or only copy the present?

Deployment never computes Ŷ (`predict_action_chunk` stops at the DiT); here it is computed as training computes it,
by the model's own functions: the dataset's frames t and t+δ (the design's δ), the state and instruction of frame t
go through the checkpoint's saved preprocessor, then `JepaWamModel.encode` gives Z_t and the policy's target Y,
`JepaWamModel.condition` the hidden states at the visual positions and `transition_head` Ŷ, under the policy's own
autocast. Of the probed camera's view, per transition:

- the patch-wise cosine of Ŷ with Y as the loss compares them (iREPA: with Y normalised over the view's patches),
  and of three references on the same transitions: "copy the present", the policy's target of (O_t, O_t) (for the
  joint target the static current E_J(Stack(O_t, O_t)); for `endpoint_diff` zero, whose cosine is 0); "training
  mean", the per-patch mean of Y over the probe's training transitions, a prediction that ignores the scene; and
  "static future", the target of (O_t+δ, O_t+δ), which sees the future frame no policy has;
- Pool(Ŷ) (mean over patches), which the residual and displacement probes read beside Pool(Z_t) and the frozen
  joint target (probes.py).
Episodes are run training split first, so that the training mean is known before the validation and test episodes.
"""

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_policy_jepawam.diagnostics import bootstrap
from lerobot_policy_jepawam.diagnostics.probes import (
    Samples,
    endpoint_displacement,
    estimate,
    paired,
    residual_trajectory,
)
from lerobot_policy_jepawam.diagnostics.sampling import TRAIN, Design
from lerobot_policy_jepawam.models.representation import transition_target
from lerobot_policy_jepawam.models.transition_head import IRepaHead, patch_cosine_distance, spatial_normalise

VERSION = 1  # of what a prediction features file holds
CHUNK = 1 << 24  # bytes read at a time when hashing the checkpoint's files


@dataclass
class PolicyFeatures:
    """Per transition of the design, in its order; the cosines are means over the probed view's patches."""

    prediction_pooled: np.ndarray  # (T, D) Pool(Ŷ)
    target_pooled: np.ndarray  # (T, D) Pool(Y), Y as the policy computes it
    cos_prediction: np.ndarray  # (T,) cos(Ŷ, Y)
    cos_copy_present: np.ndarray  # (T,) cos(Y(O_t, O_t), Y)
    cos_training_mean: np.ndarray  # (T,) cos(mean training Y, Y); NaN on the training transitions
    cos_static_future: np.ndarray  # (T,) cos(Y(O_t+δ, O_t+δ), Y)
    cos_prediction_copy: np.ndarray  # (T,) cos(Ŷ, Y(O_t, O_t)): how close Ŷ is to copying the present


# --- the checkpoint -----------------------------------------------------------------------------------------------

def load_config(path: str):
    """The checkpoint's config, for a policy whose Ŷ this module computes; ValueError naming what is wrong."""
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam  # noqa: F401  (registers jepa_wam)

    try:
        config = PreTrainedConfig.from_pretrained(path)
    except Exception as err:  # a missing directory, no config.json, no hub answer, an unknown policy type
        reason = (str(err).strip().splitlines() or [""])[0]
        raise ValueError(f"no policy checkpoint could be read there ({type(err).__name__}: {reason}); pass a "
                         "pretrained_model directory (or hub id) that lerobot-train saved") from err
    if config.type == "pi05_jepa":
        raise ValueError("a pi05_jepa checkpoint: its Ŷ comes from its future tokens against a ViT-g teacher that the "
                         "checkpoint does not hold, with pi05's own prompt and images; this section supports "
                         "jepa_wam checkpoints only. Probe the teacher with --policy.vjepa_preset=vit_giant instead")
    if config.type != "jepa_wam":
        raise ValueError(f"a {config.type} checkpoint: the section reads a jepa_wam policy's transition head")
    if config.transition_loss_weight <= 0:
        raise ValueError(f"trained with --policy.transition_loss_weight={config.transition_loss_weight} (the 'V-JEPA "
                         "only' ablation): it has no transition head, so no Ŷ to diagnose; pass a checkpoint trained "
                         "with a transition loss, or probe its encoder by --policy.vjepa_checkpoint")
    config.deploy_only, config.feature_cache, config.compile_model = False, None, False
    return config


def checkpoint_file(path: str, name: str) -> Path | None:
    """A file of a local checkpoint directory or a hub repository; None where it has none."""
    if Path(path).is_dir():
        return Path(path) / name if (Path(path) / name).is_file() else None
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(str(path), name))
    except Exception:  # no such file in the repository, or no hub
        return None


def weights_digest(path: str) -> str:
    """sha256 of the checkpoint's weights and config: names its features."""
    digest = hashlib.sha256()
    for name in ("model.safetensors", "config.json"):
        file = checkpoint_file(path, name)
        if file is None:
            raise FileNotFoundError(f"the checkpoint has no {name}")
        with file.open("rb") as f:
            while block := f.read(CHUNK):
                digest.update(block)
    return digest.hexdigest()


def checkpoint_encoder(config, path: str):
    """The checkpoint's own frozen V-JEPA, in fp32 as the frozen analyses encode: its target's encoder."""
    from lerobot_policy_jepawam.data.files import read_checkpoint_part
    from lerobot_policy_jepawam.models.vjepa import build_encoder
    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import CHECKPOINT_ENCODER

    encoder = build_encoder(config.vjepa_preset, config.vjepa_numerics)
    encoder.load_state_dict(read_checkpoint_part(path, CHECKPOINT_ENCODER), strict=True)
    return encoder.requires_grad_(False).eval()


def load_policy(config, path: str, device: str):
    """(policy, preprocessor) of the checkpoint on `device`, the preprocessor its own saved one."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    config.device = device
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(path),
                                               preprocessor_overrides={"device_processor": {"device": device}})
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    return policy.to(device).eval(), preprocessor


def training_data(path: str, meta, design: Design) -> dict:
    """Whether the policy was trained on this dataset, from its train_config.json: "same" (and which of the design's
    episodes it trained on), "other" or "unknown"."""
    file = checkpoint_file(path, "train_config.json")
    if file is None:
        return {"dataset": "unknown", "trained_episodes_by_split": None}
    from lerobot.utils.constants import HF_LEROBOT_HOME

    trained = json.loads(file.read_text()).get("dataset", {})
    repo_id, root = trained.get("repo_id"), trained.get("root")
    same = repo_id == meta.repo_id and Path(root or HF_LEROBOT_HOME / repo_id).resolve() == Path(meta.root).resolve()
    out = {"dataset": "same" if same else "other", "trained_repo_id": repo_id, "trained_root": root,
           "trained_episodes_by_split": None}
    if same:
        listed = trained.get("episodes")
        seen = np.array([listed is None or e.index in listed for e in design.episodes])
        out["trained_episodes_by_split"] = [int((seen & (design.split == k)).sum()) for k in range(3)]
    return out


def settings(config, digest: str, compute: str, meta, camera: str, design: Design, seed: int) -> dict:
    """What the prediction features are of: a file is reused only where all of it agrees."""
    return {"version": VERSION, "policy_sha256": digest, "type": config.type, "compute_dtype": compute,
            "camera": camera, "dataset": {"repo_id": meta.repo_id, "total_frames": meta.total_frames,
                                          "total_episodes": meta.total_episodes, "fps": meta.fps},
            "gap_step_frames": design.step, "seed": seed}


# --- Ŷ as training computes it --------------------------------------------------------------------------------------

def policy_batch(preprocessor, frames: dict[str, tuple[Tensor, Tensor]], states: np.ndarray, tasks: list[str]):
    """The preprocessed batch of transitions: `frames` {camera: (frames t, frames t+δ), each (n, 3, H, W) in [0, 1]},
    `states` (n, 2, S) of t and t+δ, the instructions of frame t; on the axis training's [0, δ] frames come on."""
    from lerobot.utils.constants import OBS_STATE

    batch = {camera: torch.stack(pair, 1) for camera, pair in frames.items()}
    return preprocessor(batch | {OBS_STATE: torch.as_tensor(states, dtype=torch.float32), "task": list(tasks)})


def compared_target(head, target: Tensor) -> Tensor:
    """Y as the head's loss compares Ŷ with it (`TransitionHead.loss`, `IRepaHead.loss`)."""
    return spatial_normalise(target, head.grid**2) if isinstance(head, IRepaHead) else target.float()


@torch.no_grad()
def prediction(policy, batch: dict) -> dict[str, Tensor]:
    """Ŷ, Y and the references of a preprocessed batch, (B, V·N, D) over all of the policy's views, Y and the
    references as the loss compares them."""
    from lerobot_policy_jepawam.policies.jepa_wam.camera_frames import camera_frames

    model = policy.model
    images, future = camera_frames(policy.config, batch)
    with policy._autocast():
        z_t, target = model.encode(images, future)
        q_wm, _, _ = model.condition(z_t, policy._tasks(batch, len(z_t)))
        predicted = model.transition_head(q_wm)
        copy = transition_target(model.encoder, model.target_kind, images, images)
        static_future = transition_target(model.encoder, model.target_kind, future, future)
    head = model.transition_head
    return {"prediction": predicted.float(), "target": compared_target(head, target),
            "copy_present": compared_target(head, copy), "static_future": compared_target(head, static_future)}


def _cos(a: Tensor, b: Tensor) -> np.ndarray:
    """(B,) mean over patches of the patch-wise cosine, by the loss's own function."""
    return (1 - patch_cosine_distance(a, b.expand_as(a), dim=1)).cpu().numpy()


def predict(policy, preprocessor, design: Design, readers: dict, camera: str, states: np.ndarray,
            frame_tasks: list[str], show_progress: bool = True) -> PolicyFeatures:
    """PolicyFeatures of every transition of `design`; `readers` {camera: CameraFrames} of every policy camera,
    `states` and `frame_tasks` by global frame index."""
    from tqdm import tqdm

    view = list(policy.config.camera_keys).index(camera)
    patches = policy.model.encoder.spec.num_patches
    of_view = slice(view * patches, (view + 1) * patches)
    out = {"prediction_pooled": {}, "target_pooled": {}, "cos_prediction": {}, "cos_copy_present": {},
           "cos_training_mean": {}, "cos_static_future": {}, "cos_prediction_copy": {}}
    mean, count = None, 0
    order = np.argsort(design.split, kind="stable")  # training episodes first
    for position in tqdm(order, desc="policy's prediction", unit="episode", disable=not show_progress):
        episode, transitions = design.episodes[position], np.flatnonzero(design.transition_episode == position)
        start, end = design.transition_start[transitions], design.transition_end[transitions]
        index = np.unique(np.concatenate([start, end]))
        frames = {}
        for key, reader in readers.items():
            pixels = reader.read(episode, index)
            frames[key] = (pixels[np.searchsorted(index, start)], pixels[np.searchsorted(index, end)])
        batch = policy_batch(preprocessor, frames, np.stack([states[start], states[end]], 1),
                             [frame_tasks[i] for i in start])
        y = {name: value[:, of_view] for name, value in prediction(policy, batch).items()}
        values = {"prediction_pooled": y["prediction"].mean(1).cpu().numpy(),
                  "target_pooled": y["target"].mean(1).cpu().numpy(),
                  "cos_prediction": _cos(y["prediction"], y["target"]),
                  "cos_copy_present": _cos(y["copy_present"], y["target"]),
                  "cos_static_future": _cos(y["static_future"], y["target"]),
                  "cos_prediction_copy": _cos(y["prediction"], y["copy_present"])}
        if design.split[position] == TRAIN:
            total = y["target"].double().sum(0)
            mean, count = (total if mean is None else mean + total), count + len(transitions)
            values["cos_training_mean"] = np.full(len(transitions), np.nan)
        else:
            values["cos_training_mean"] = _cos(y["target"], (mean / count).float()[None])
        for name, value in values.items():
            for transition, row in zip(transitions, value, strict=True):
                out[name][int(transition)] = row
    return PolicyFeatures(**{name: np.stack([rows[t] for t in range(len(design.transition_start))])
                             for name, rows in out.items()})


# --- the analyses -------------------------------------------------------------------------------------------------

def analyse(own: PolicyFeatures, frozen, design: Design, states: np.ndarray, counts: np.ndarray) -> dict:
    """(i) the test transitions' cosines and (ii) the residual and displacement probes on Pool(Ŷ), beside Pool(Z_t)
    and the frozen joint target; on `counts`' resamples of the test episodes, as the frozen analyses."""
    s = Samples(design, design.transition_episode)

    def mean(values: np.ndarray):
        return lambda c: bootstrap.ratio(c, values[s.test], np.ones(int(s.test.sum())), s.test_episode)

    cosine = {"prediction": mean(own.cos_prediction), "copy_present": mean(own.cos_copy_present),
              "training_mean": mean(own.cos_training_mean), "static_future": mean(own.cos_static_future)}
    result = {"test_transitions": int(s.test.sum()),
              "cosine": {name: estimate(counts, statistic) for name, statistic in cosine.items()}}
    for reference in ("copy_present", "training_mean"):
        result["cosine"][f"prediction_minus_{reference}"] = paired(counts, cosine["prediction"], cosine[reference])
    result["cosine"]["prediction_to_copy_present"] = estimate(counts, mean(own.cos_prediction_copy))
    representations = {"current": frozen.pooled(design.transition_start), "prediction": own.prediction_pooled,
                       "joint": frozen.transition_joint}
    compared = (("prediction", "current"), ("joint", "prediction"))
    result["residual"] = residual_trajectory(None, design, states, counts, representations, compared)
    result["displacement"] = endpoint_displacement(None, design, states, counts, representations, compared)
    return result
