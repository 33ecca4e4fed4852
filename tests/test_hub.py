"""What a user of a pushed policy meets: the model card `push_model_to_hub` uploads, its Python snippet run in a
fresh interpreter (no CLI, so no plugin discovery), and fine-tuning through `--peft.*`."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import yaml
from helpers import BIN, _run, jepa_config, make_batch, observation, write_dataset
from lerobot.configs.default import DatasetConfig
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies import pretrained
from peft import PeftModel

from lerobot_policy_jepawam.policies.jepa_wam.modeling_jepawam import JepaWamPolicy
from lerobot_policy_jepawam.policies.model_card import INSTALL, PAPER, PAPER_URL, hub_repo
from lerobot_policy_jepawam.policies.pi05_jepa.modeling_pi05jepa import PI05JepaPolicy
from lerobot_policy_jepawam.testing.tiny import tiny_pi05

CHECKPOINT = Path(__file__).parent / "artifacts" / "checkpoint_v0_1"
PROCESSOR_FILES = ["policy_preprocessor.json", "policy_preprocessor_step_3_normalizer_processor.safetensors",
                   "policy_postprocessor.json", "policy_postprocessor_step_0_unnormalizer_processor.safetensors"]


def card_metadata(card: str) -> dict:
    return yaml.safe_load(card.split("---")[1])


def snippet(card: str) -> str:
    return re.search(r"```python\n(.*?)```", card, re.DOTALL).group(1)


def test_pushed_card_names_paper_install_type_base_model_dataset_and_steps(make_config, tmp_path, monkeypatch):
    uploads = {}

    class Hub:  # `HfApi` as `push_model_to_hub` calls it
        def create_repo(self, repo_id, private, exist_ok):
            return SimpleNamespace(repo_id=repo_id)

        def upload_folder(self, repo_id, folder_path, **kwargs):
            uploads.update(repo_id=repo_id, readme=(Path(folder_path) / "README.md").read_text())
            return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))

    monkeypatch.setattr(pretrained, "HfApi", Hub)
    root = write_dataset(tmp_path / "data", episodes=2, length=6)
    policy = JepaWamPolicy(make_config(repo_id="me/jepa_wam_toy"))
    policy.config.qwen_model = "Qwen/Qwen2.5-0.5B"  # as a real run names it; the tiny one is a local directory
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/jepawam_toy"), policy=policy.config, steps=1234,
                              batch_size=8)
    policy.push_model_to_hub(cfg, dataset_meta=LeRobotDatasetMetadata("local/jepawam_toy", root=root))

    card = uploads["readme"]
    assert card_metadata(card) | {"tags": None} == dict(
        base_model="Qwen/Qwen2.5-0.5B", datasets="local/jepawam_toy", library_name="lerobot", license="apache-2.0",
        model_name="jepa_wam", pipeline_tag="robotics", tags=None)
    assert {"jepa_wam", "lerobot", "robotics"} <= set(card_metadata(card)["tags"])
    for line in [f"[{PAPER}]({PAPER_URL}) (AAAI-27)", INSTALL, "**Policy type:** `jepa_wam`",
                 "**Base VLM:** [Qwen/Qwen2.5-0.5B](https://huggingface.co/Qwen/Qwen2.5-0.5B), with LoRA",
                 "**Dataset:** [local/jepawam_toy](https://huggingface.co/datasets/local/jepawam_toy) (2 episodes, "
                 "12 frames at 10 FPS)", "**Training:** 1234 steps at batch size 8",
                 "import lerobot_policy_jepawam", 'path = "me/jepa_wam_toy"', '"task": "pick up the red block"']:
        assert line in card, line
    assert "Imported from" not in card and "Fine-tuned from" not in card


def test_card_of_a_fine_tuned_imported_release_and_of_pi05_jepa(make_config):
    """The release a policy was imported from and the hub checkpoint it was fine-tuned from; a local path is no hub
    repository, so it is neither linked nor the base model."""
    config = make_config(release_source="jepavla-libero--20260723/checkpoints/step-040000-epoch-37-loss=0.0262.pt")
    config.pretrained_path = "me/jepa_wam_libero"
    policy = JepaWamPolicy(config)
    card = policy.generate_model_card(None, "jepa_wam", None, None).content
    assert card_metadata(card)["base_model"] == "me/jepa_wam_libero"
    assert "**Fine-tuned from:** [me/jepa_wam_libero](https://huggingface.co/me/jepa_wam_libero)\n" in card
    assert "**Imported from:** the authors' release, `jepavla-libero--20260723/checkpoints/step-040000" in card
    assert "**Base VLM:** `qwen`, with LoRA" in card  # the tiny Qwen's local directory
    assert "Dataset" not in card and "Training:" not in card

    with tiny_pi05():
        pi05 = PI05JepaPolicy(jepa_config(pretrained_path="lerobot/pi05_base", license="gemma"))
    card = pi05.generate_model_card("me/libero", "pi05_jepa", pi05.config.license, ["libero"]).content
    assert card_metadata(card)["base_model"] == "lerobot/pi05_base" and card_metadata(card)["license"] == "gemma"
    assert {"libero", "pi05_jepa"} <= set(card_metadata(card)["tags"])
    for line in [f"[{PAPER}]({PAPER_URL})", INSTALL, "**Policy type:** `pi05_jepa`", "**Base VLM:** PaliGemma",
                 "**Fine-tuned from:** [lerobot/pi05_base]", "import lerobot_policy_jepawam"]:
        assert line in card, line
    assert hub_repo(CHECKPOINT) is None and hub_repo("tiny-qwen") is None and hub_repo("a/b/c") is None


def peft_adapter(directory: Path) -> tuple[PeftModel, Path]:
    """checkpoint_v0_1 fine-tuned one step through `--peft.method_type=LORA`'s defaults, saved as lerobot-train
    saves a PEFT checkpoint: adapter, config (`use_peft`) and the processors."""
    policy = JepaWamPolicy.from_pretrained(CHECKPOINT)
    policy.config.pretrained_path = CHECKPOINT
    peft = policy.wrap_with_peft(peft_cli_overrides={"method_type": "LORA", "r": 4})
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=1.0)
    peft(make_batch())[0].backward()
    optimizer.step()
    peft.save_pretrained(directory)
    policy.config.save_pretrained(directory)
    for name in PROCESSOR_FILES:
        shutil.copy(CHECKPOINT / name, directory)
    return peft, directory


def test_peft_adapts_the_dit_and_trains_qwens_own_lora_on(tmp_path):
    peft, directory = peft_adapter(tmp_path / "adapter")
    trained = {name.removeprefix("base_model.model."): p.detach().clone()
               for name, p in peft.named_parameters() if p.requires_grad}
    assert all(".lora_" in name for name in trained)
    assert {name.split(".")[1] for name in trained} == {"action_expert", "predictor"}
    # Qwen's LoRA is the policy's own, moved by the step; the DiT's adapters are new.
    own = JepaWamPolicy.from_pretrained(CHECKPOINT).state_dict()
    qwen = [name for name in trained if name.startswith("model.predictor.llm.")]
    assert qwen and all(name in own and not torch.equal(own[name], trained[name]) for name in qwen)
    assert all(name not in own for name in trained if name.startswith("model.action_expert."))

    # Loaded as LeRobot's `make_policy` loads a PEFT checkpoint: the base policy, then the adapter.
    config = PreTrainedConfig.from_pretrained(directory)
    assert config.use_peft
    loaded = PeftModel.from_pretrained(JepaWamPolicy.from_pretrained(CHECKPOINT, config=config), directory)
    state = {name.removeprefix("base_model.model."): p for name, p in loaded.named_parameters()}
    assert all(torch.equal(state[name], value) for name, value in trained.items())

    config.deploy_only = True
    with pytest.raises(ValueError, match="drop `--policy.deploy_only` for a PEFT checkpoint"):
        JepaWamPolicy.from_pretrained(CHECKPOINT, config=config)


@pytest.mark.parametrize("targets", [["q_proj"], "all-linear"])
def test_peft_targets_on_qwen_would_replace_its_lora_and_are_refused(targets):
    policy = JepaWamPolicy.from_pretrained(CHECKPOINT)
    policy.config.pretrained_path = CHECKPOINT
    with pytest.raises(ValueError, match=r"reaches Qwen, whose trained LoRA a new adapter of the same name would"):
        policy.wrap_with_peft(peft_cli_overrides={"method_type": "LORA", "target_modules": targets})


def card_snippet(directory: Path, adapter: bool) -> str:
    """The card's Python for the policy in `directory`, as it would read on the hub for that repository."""
    policy = JepaWamPolicy.from_pretrained(CHECKPOINT)
    policy.config.repo_id, policy.config.use_peft = str(directory), adapter
    return snippet(policy.generate_model_card(None, "jepa_wam", None, None).content)


def fresh_python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=600)


def test_without_the_cards_import_line_lerobot_does_not_know_the_policy(tmp_path):
    run = fresh_python(card_snippet(CHECKPOINT, False).replace("import lerobot_policy_jepawam", "pass"), tmp_path)
    assert run.returncode == 1 and re.search(r"Policy type 'jepa_wam' .* is not registered", run.stderr), run.stderr


@pytest.mark.slow
@pytest.mark.parametrize("adapter", [False, True], ids=["checkpoint", "peft_adapter"])
def test_card_snippet_loads_and_acts_in_a_fresh_interpreter(tmp_path, adapter):
    """The card's Python, verbatim, in an interpreter that never ran a LeRobot CLI (~15 s of imports)."""
    directory = peft_adapter(tmp_path / "adapter")[1] if adapter else CHECKPOINT
    code = card_snippet(directory, adapter) + "import json\nprint(json.dumps(action.tolist()))\n"
    run = fresh_python(code, tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    action = torch.tensor(json.loads(run.stdout.splitlines()[-1]))
    assert action.shape == (1, 4) and torch.isfinite(action).all()


@pytest.mark.slow
def test_lerobot_train_fine_tunes_a_checkpoint_through_peft(tmp_path):
    """`lerobot-train --policy.path=<ckpt> --peft.method_type=LORA`: the checkpoint is an adapter on the DiT plus
    Qwen's LoRA, which LeRobot's `make_policy` loads onto the base policy and which acts."""
    from lerobot.policies.factory import make_policy

    root = write_dataset(tmp_path / "data")
    out = tmp_path / "train"
    _run([str(BIN / "lerobot-train"), f"--policy.path={CHECKPOINT}", "--policy.push_to_hub=false",
          "--dataset.repo_id=local/jepawam_toy", f"--dataset.root={root}", "--peft.method_type=LORA", "--peft.r=4",
          "--batch_size=2", "--num_workers=0", "--steps=2", "--save_freq=2", "--wandb.enable=false",
          f"--output_dir={out}"], tmp_path)
    saved = out / "checkpoints" / "000002" / "pretrained_model"
    assert {"adapter_model.safetensors", "adapter_config.json", "config.json"} <= {p.name for p in saved.iterdir()}
    assert not (saved / "model.safetensors").exists()

    config = PreTrainedConfig.from_pretrained(saved)
    config.pretrained_path = saved
    policy = make_policy(config, ds_meta=LeRobotDatasetMetadata("local/jepawam_toy", root=root))
    assert isinstance(policy, PeftModel)
    chunk = policy.predict_action_chunk(observation(make_batch(batch_size=1, with_future=False)))
    assert chunk.shape == (1, 4, 4) and torch.isfinite(chunk).all()
