"""Files as this package writes and reads them: whole or not at all.

Every file it writes appears under its final name only when complete (`write_atomically`), so a run killed while
writing, or a rank reading what another writes, finds the old file or the new one. LeRobot writes
`checkpoints/<step>/` in place and points `checkpoints/last` at it only once it is complete; `save_atomically` does
the same for the policy's own files (`config.json`, `model.safetensors`, `qwen/`), and a damaged or incomplete
checkpoint is refused in one error naming the file.
"""

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from safetensors import SafetensorError

STAGING_PREFIX = ".saving-"
TEMPORARY = ".tmp"  # in the names that `write_atomically` writes first
WEIGHTS = "model.safetensors"


def write_atomically(path: Path, write: Callable[[Path], object]) -> None:
    """`write(tmp)`, then rename `tmp` onto `path`. `tmp` is this process's own name (ranks of one run may race)
    and keeps `path`'s suffix, which `np.save` would otherwise add."""
    tmp = path.with_name(f"{path.stem}.{os.getpid()}{TEMPORARY}{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:  # what a failed write left behind
        if tmp.is_dir():
            shutil.rmtree(tmp)
        tmp.unlink(missing_ok=True)


def save_atomically(directory: Path, write: Callable[[Path], None]) -> None:
    """`write(staging)` into a staging directory inside `directory`, then move what it wrote into place, weights
    last: a kill at any point leaves the previous files or the new ones, never a partly written file."""
    directory = Path(directory)
    for leftover in directory.glob(f"{STAGING_PREFIX}*"):  # from an earlier save that was killed
        shutil.rmtree(leftover, ignore_errors=True)
    with tempfile.TemporaryDirectory(prefix=STAGING_PREFIX, dir=directory) as staging:
        staging = Path(staging)
        write(staging)
        for item in sorted(staging.iterdir(), key=lambda p: p.name == WEIGHTS):
            target = directory / item.name
            if item.is_dir() and target.is_dir():  # a directory cannot be renamed over a non-empty one
                target.rename(staging / f"{item.name}.old")
            os.replace(item, target)


def check_qwen_files(checkpoint: str | Path, qwen_dir: Path) -> None:
    """Refuse a JEPA-WAM checkpoint that lacks the Qwen config and tokenizer rebuilding its predictor needs."""
    missing = [name for name in ("config.json", "tokenizer_config.json") if not (qwen_dir / name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{checkpoint} lacks {', '.join(f'{qwen_dir.name}/{name}' for name in missing)}: a JEPA-WAM checkpoint "
            f"keeps Qwen's config and tokenizer in `{qwen_dir.name}/` beside {WEIGHTS}. Copy or upload the whole "
            "directory that `save_pretrained`/lerobot-train wrote, not only its files.")


def read_safetensors(model_file: str | Path, read: Callable[[str], object]):
    """`read(model_file)` with a damaged file (truncated, bad header) refused by name instead of safetensors'
    bare message. Bytes flipped inside a tensor are not detected: safetensors stores no checksum."""
    try:
        return read(str(model_file))
    except SafetensorError as err:
        raise ValueError(f"{model_file} is damaged or incomplete ({err}): it is not a whole safetensors file, e.g. "
                         "from a run killed while saving it or a broken copy. Load the previous checkpoint "
                         "(`checkpoints/last` points at the last complete one) or copy/download it again.") from err


def read_checkpoint_part(checkpoint: str | Path, prefix: str) -> dict:
    """The tensors under `prefix` (prefix removed) of a policy checkpoint's model.safetensors: a local directory or a
    hub repository."""
    from safetensors import safe_open

    path = Path(checkpoint)
    if path.is_dir():
        model_file = path / WEIGHTS
    else:
        from huggingface_hub import hf_hub_download

        model_file = hf_hub_download(str(checkpoint), WEIGHTS)

    def read(name: str) -> dict:
        with safe_open(name, framework="pt") as f:
            return {k[len(prefix):]: f.get_tensor(k) for k in f.keys() if k.startswith(prefix)}

    return read_safetensors(model_file, read)
