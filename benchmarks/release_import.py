"""`jepawam-import` at full size: wall time and peak RSS, then the imported directory loaded and acting once.

    PYTHONPATH=src python -m benchmarks.release_import --root /tmp/release_import

Writes a synthetic release in the published layout (their README's `hf download` paths) with random weights:
`checkpoints/libero/<run>/{config.json, dataset_statistics.json, checkpoints/step-040000-epoch-37-loss=0.0262.pt}`,
the checkpoint holding ViT-L/16-384 V-JEPA in bf16, Qwen2.5-0.5B PEFT-wrapped with LoRA unmerged (and the copy of its
LM head the release stores), projector, DiT action head and cosine head in fp32 (official.md §7). Its names and
shapes are the import's rules run backwards over the full-size meta policy, which tests/test_release_import.py holds
to the published layout; its config.json is their schema at the release (tests/artifacts/release_schema). Beside it
a Qwen2.5-0.5B config with a tiny tokenizer, since the import reads only the tokenizer's files. Then it runs
`jepawam-import` in a process of its own (wall time, peak RSS from the kernel's `wait4`) and, in another,
`JepaWamPolicy.from_pretrained` on the directory and one action chunk from a 384-px two-view observation through
its processors. The root is deleted at the end unless `--keep`.
"""

import argparse
import json
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

from lerobot_policy_jepawam.policies.jepa_wam.precision import describe_cpu

RELEASE_SCHEMA = Path(__file__).parents[1] / "tests" / "artifacts" / "release_schema" / "config.json"
RUN = json.loads(RELEASE_SCHEMA.read_text())["run_id"]
STEP = "step-040000-epoch-37-loss=0.0262.pt"
RELEASE_VOCAB = 151680  # len(Qwen2.5's tokenizer) rounded up to 64, as Prismatic resizes the table
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
TASK = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def release_layout(qwen_dir: Path) -> dict[str, dict[str, tuple[tuple[int, ...], torch.dtype]]]:
    """Group -> {release key: (shape, dtype)} of the full-size release."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.constants import ACTION, OBS_STATE

    from lerobot_policy_jepawam.policies.jepa_wam.configuration_jepawam import JepaWamConfig
    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
    from lerobot_policy_jepawam.release.importer import GROUPS, POLICY_ONLY, RULES, UNUSED

    cameras = JepaWamConfig.__dataclass_fields__["camera_keys"].default_factory()
    config = JepaWamConfig(
        preset="libero_release", vjepa_checkpoint=None, qwen_model=str(qwen_dir), dtype="float32", device="cpu",
        input_features={**{c: PolicyFeature(FeatureType.VISUAL, (3, 384, 384)) for c in cameras},
                        OBS_STATE: PolicyFeature(FeatureType.STATE, (8,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (7,))})
    with torch.device("meta"):
        state = JepaWamPolicy(config, from_checkpoint_dir=str(qwen_dir)).state_dict()
    layout = {group: {} for group in GROUPS}
    for name, tensor in state.items():
        if name in POLICY_ONLY:
            continue
        group, old, new = next((g, old, new) for g, rules in RULES.items() for old, new in rules
                               if name.startswith(new))
        dtype = torch.bfloat16 if group == "vision_backbone" else torch.float32
        layout[group][old + name.removeprefix(new)] = (tuple(tensor.shape), dtype)
    llm = layout["llm_backbone"]
    embed = next(k for k in llm if k.endswith("embed_tokens.weight"))
    llm[embed] = llm[UNUSED["llm_backbone"][0]] = ((RELEASE_VOCAB, llm[embed][0][1]), torch.float32)
    return layout


def write_release(root: Path) -> None:
    """The run directory of the published layout and a Qwen2.5-0.5B config + tokenizer directory under `root`."""
    from transformers import Qwen2Config

    from lerobot_policy_jepawam.testing.tiny import QWEN25_05B, write_tiny_qwen

    qwen_dir = write_tiny_qwen(root / "Qwen2.5-0.5B", corpus=[TASK])
    (qwen_dir / "model.safetensors").unlink()
    Qwen2Config(**QWEN25_05B).save_pretrained(qwen_dir)
    run = root / "checkpoints" / "libero" / RUN
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(RELEASE_SCHEMA, run / "config.json")
    g = torch.Generator().manual_seed(0)

    def quantiles(n: int, mask: list[bool] | None = None) -> dict:
        low, high = -torch.rand(n, generator=g), torch.rand(n, generator=g)
        return {"q01": low.tolist(), "q99": high.tolist()} | ({"mask": mask} if mask else {})

    statistics = {f"{suite}_no_noops": {"action": quantiles(7, [True] * 6 + [False]), "proprio": quantiles(8)}
                  for suite in SUITES}
    (run / "dataset_statistics.json").write_text(json.dumps(statistics))
    groups = {group: {key: torch.empty(shape, dtype=dtype).normal_(0, 0.02, generator=g)
                      for key, (shape, dtype) in keys.items()}
              for group, keys in release_layout(qwen_dir).items()}
    torch.save({"model": groups}, run / "checkpoints" / STEP)


def child(command: list[str]) -> tuple[float, int]:
    """Wall seconds and peak RSS (bytes) of a command run in a process of its own."""
    start = time.perf_counter()
    pid = subprocess.Popen(command).pid
    _, status, usage = os.wait4(pid, 0)
    if os.waitstatus_to_exitcode(status):
        sys.exit(f"{command[0]} failed")
    return time.perf_counter() - start, usage.ru_maxrss * 1024


def act(directory: Path, results: multiprocessing.Queue) -> None:
    """Load the imported directory as lerobot-eval does, then one chunk from a 384-px observation."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from lerobot.utils.constants import OBS_STATE

    from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy

    start = time.perf_counter()
    policy = JepaWamPolicy.from_pretrained(directory).eval()
    pre = PolicyProcessorPipeline.from_pretrained(directory, "policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(directory, "policy_postprocessor.json",
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    loaded = time.perf_counter()
    g = torch.Generator().manual_seed(0)
    observation = {key: torch.rand(1, 3, 384, 384, generator=g) for key in policy.config.camera_keys}
    action = post(policy.select_action(pre(observation | {OBS_STATE: torch.zeros(1, 8), "task": [TASK]})))
    done = time.perf_counter()
    results.put({"load_s": loaded - start, "chunk_s": done - loaded, "action": action[0].tolist(),
                 "finite": bool(torch.isfinite(action).all()),
                 "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="where to write the release (about 11 GB in all)")
    parser.add_argument("--keep", action="store_true", help="keep the release and the imported directory")
    args = parser.parse_args()
    spawn = multiprocessing.get_context("spawn")
    print(describe_cpu(), f"| {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, load average "
          f"{os.getloadavg()[0]:.1f}")
    try:
        start = time.perf_counter()
        writer = spawn.Process(target=write_release, args=(args.root,))
        writer.start()
        writer.join()
        checkpoint = args.root / "checkpoints" / "libero" / RUN / "checkpoints" / STEP
        print(f"synthetic release written in {time.perf_counter() - start:.0f} s: {checkpoint.stat().st_size:,} B")
        out = args.root / "jepa_wam_libero_spatial"
        seconds, peak = child([str(Path(sys.executable).parent / "jepawam-import"), f"--checkpoint={checkpoint}",
                               "--unnorm_key=libero_spatial_no_noops", f"--output_dir={out}",
                               f"--qwen_model={args.root / 'Qwen2.5-0.5B'}"])
        size = checkpoint.stat().st_size
        written = (out / "model.safetensors").stat().st_size
        print(f"import: {seconds:.0f} s, peak RSS {peak / 1e9:.2f} GB = {peak / size:.2f} x the checkpoint; "
              f"model.safetensors {written:,} B")
        results = spawn.Queue()
        actor = spawn.Process(target=act, args=(out, results))
        actor.start()
        acted = results.get()
        actor.join()
        print(f"from_pretrained + processors: {acted['load_s']:.0f} s; one chunk: {acted['chunk_s']:.1f} s; "
              f"peak RSS {acted['peak_rss'] / 1e9:.2f} GB; first action {[round(a, 3) for a in acted['action']]}"
              f"{'' if acted['finite'] else ' (NOT FINITE)'}")
        print(f"load average {os.getloadavg()[0]:.1f}")
    finally:
        if not args.keep:
            shutil.rmtree(args.root, ignore_errors=True)


if __name__ == "__main__":
    main()
