"""The frozen representations the five analyses probe, encoded once and cached.

Each in the encoding mode the paper's appendix defines, computed by the policy's own functions
(models/representation.py):
- joint: E_J(Stack_time(O_t, O_f)), the video path of the 2-frame clip (`joint_target`, the policy's target);
- current and future: E_J(O) through the image path (`encode_current`, as Z_t); the endpoint difference is
  future - current, the `endpoint_diff` ablation's target;
- the spatial controls E_J(Stack(O, O)) of either endpoint, in the same 2-frame mode (`joint_target` of a frame
  with itself).
Pool is the mean over patches, so Pool(E_J(O_f)) - Pool(E_J(O_t)) is also the pooled `endpoint_diff` target. The
spatial diagnostic needs patches: its r_p maps and RGB change are kept per held-out transition instead.

Every frame an episode needs is decoded once and resized once to the encoder's input; the episode's frames, then
its clips, are encoded as one batch each. The features are kept in `<output_dir>/features/<key>.npz`, the key a
hash of the encoder's weights (`feature_cache.encoder_fingerprint`), the dataset, the camera and the design (gap
step, seed), so a later run with other `--probes` reads them back.
"""

import hashlib
import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_policy_jepawam.data.feature_cache import encoder_fingerprint
from lerobot_policy_jepawam.data.files import write_atomically
from lerobot_policy_jepawam.diagnostics import spatial
from lerobot_policy_jepawam.diagnostics.sampling import TEST, Design
from lerobot_policy_jepawam.models.representation import encode_current, joint_target
from lerobot_policy_jepawam.models.vjepa import PREPROCESSING, VJEPAEncoder, resize

VERSION = 1  # of what a features file holds; a change makes old files unused, never misread
FIGURE_TRANSITIONS = 4  # held-out transitions whose frames the spatial figure shows


@dataclass
class Features:
    frame_index: np.ndarray  # (U,) sorted global indices of every frame encoded alone
    frame_pooled: np.ndarray  # (U, D) Pool(E_J(O)), image path
    pair_joint: np.ndarray  # (P, D) Pool(E_J(Stack(O_f-g, O_f))) per gap pair
    transition_joint: np.ndarray  # (T, D) Pool(E_J(Stack(O_t, O_t+δ))) per transition
    spatial_transition: np.ndarray  # (K,) the held-out transitions, as positions among the transitions
    spatial_residual: np.ndarray  # (K, 3, N) r_p against spatial.CONTROLS
    rgb_change: np.ndarray  # (K, N)
    figure_transition: np.ndarray  # (F,) transitions whose frames are kept for the figure
    figure_frames: np.ndarray  # (F, 2, S, S, 3) uint8: O_t and O_t+δ as the encoder sees them

    def pooled(self, frames: np.ndarray) -> np.ndarray:
        """Pool(E_J(O)) of each global frame index."""
        return self.frame_pooled[np.searchsorted(self.frame_index, frames)]


def settings(encoder: VJEPAEncoder, meta, camera: str, design: Design, seed: int) -> dict:
    """What the features are of: a features file is reused only where all of it agrees."""
    spec = encoder.spec
    return {"version": VERSION, "encoder_sha256": encoder_fingerprint(encoder),
            "encoder": {"embed_dim": spec.embed_dim, "depth": spec.depth, "patch_size": spec.patch_size,
                        "resolution": spec.img_size},
            "preprocessing": PREPROCESSING, "pool": "mean over patches",
            "dataset": {"repo_id": meta.repo_id, "total_frames": meta.total_frames,
                        "total_episodes": meta.total_episodes, "fps": meta.fps},
            "camera": camera, "gap_step_frames": design.step, "seed": seed}


def path_for(directory: Path, description: dict) -> Path:
    key = hashlib.sha256(json.dumps(description, sort_keys=True).encode()).hexdigest()[:16]
    return Path(directory) / "features" / f"{key}.npz"


def _pool(tokens: Tensor) -> np.ndarray:
    return tokens.mean(1).cpu().numpy()


def _figure_picks(design: Design) -> np.ndarray:
    held_out = np.flatnonzero(design.split[design.transition_episode] == TEST)
    return np.unique(held_out[np.linspace(0, len(held_out) - 1, FIGURE_TRANSITIONS).round().astype(int)])


def _encode_episode(encoder: VJEPAEncoder, design: Design, position: int, pixels: Tensor, index: np.ndarray,
                    figure: np.ndarray) -> dict[str, np.ndarray]:
    """The features of episode `position` from its needed frames `pixels` (n, 3, S, S) at global `index`."""
    def clips(frames: np.ndarray) -> Tensor:  # (n, 1 view, 3, S, S)
        return pixels[np.searchsorted(index, frames)][:, None]

    pairs = design.pair_episode == position
    transitions = np.flatnonzero(design.transition_episode == position)
    current, future = clips(design.transition_start[transitions]), clips(design.transition_end[transitions])
    joint = joint_target(encoder, current, future)
    out = {"frame_index": index, "frame_pooled": _pool(encode_current(encoder, pixels[:, None])),
           "pair_joint": _pool(joint_target(encoder, clips(design.pair_current[pairs]),
                                            clips(design.pair_future[pairs]))),
           "transition_joint": _pool(joint)}
    if design.split[position] == TEST:
        maps = spatial.residual_maps(joint, joint_target(encoder, current, current),
                                     joint_target(encoder, future, future))
        shown = np.isin(transitions, figure)
        frames = torch.stack([current[shown, 0], future[shown, 0]], 1)  # (F, 2, 3, S, S)
        out |= {"spatial_transition": transitions, "spatial_residual": maps.cpu().numpy(),
                "rgb_change": spatial.rgb_change(current[:, 0], future[:, 0], encoder.spec.patch_size).cpu().numpy(),
                "figure_transition": transitions[shown],
                "figure_frames": (frames.permute(0, 1, 3, 4, 2) * 255).round().to(torch.uint8).cpu().numpy()}
    return out


@torch.no_grad()
def encode(encoder: VJEPAEncoder, design: Design, frames, device: str, show_progress: bool = True) -> Features:
    """Every representation of `design`, reading frames with `frames.read(episode, global_indices)`."""
    from tqdm import tqdm

    encoder = encoder.to(device).eval()
    size = encoder.spec.img_size
    figure = _figure_picks(design)
    parts: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(Features)}
    for position, episode in enumerate(tqdm(design.episodes, desc="V-JEPA features", unit="episode",
                                            disable=not show_progress)):
        index = design.frames_of(position)
        pixels = resize(frames.read(episode, index).to(device, torch.float32), (size, size))
        for name, value in _encode_episode(encoder, design, position, pixels, index, figure).items():
            parts[name].append(value)
    return Features(**{name: np.concatenate(value) for name, value in parts.items()})


def load_or_encode(path: Path, description: dict, make, kind: type = Features):
    """The `kind` dataclass of arrays at `path` when it was made with `description`, else `make()`'s, saved there.
    Also whether it was read back."""
    if path.is_file():
        with np.load(path) as stored:
            if json.loads(str(stored["settings"])) == description:
                return kind(**{f.name: stored[f.name] for f in fields(kind)}), True
    made = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f.name: getattr(made, f.name) for f in fields(kind)}
    write_atomically(path, lambda tmp: np.savez(tmp, settings=json.dumps(description, sort_keys=True), **arrays))
    return made, False
