"""Config keys that 0.1.0 saved. It wrote a test hook, since removed, into every pi05_jepa config.json as
`"tiny_backbones": false`. draccus refuses a key that names no field, and decodes a resumed run's train_config.json
straight into the policy's dataclass (no decoder of ours is asked), so the key stays a field: read past, set by no
flag, used by nothing, and never written again. Can go in 0.2.0: a 0.1.0 checkpoint saved again by 0.1.x has
lost the key."""

from dataclasses import field

from draccus.parsers.encoding import encode, encode_choice, encode_dataclass
from draccus.utils import is_choice_type

TINY_BACKBONES = "tiny_backbones"


def reads_tiny_backbones(config_class: type) -> type:
    """Class decorator, inside `@dataclass`: `config_class` reads a config.json with `tiny_backbones` and writes one
    without it."""
    config_class.__annotations__ = {**config_class.__dict__.get("__annotations__", {}), TINY_BACKBONES: bool}
    setattr(config_class, TINY_BACKBONES, field(default=False, init=False, repr=False, compare=False))

    @encode.register(config_class)
    def _encode(config, declared_type=None) -> dict:
        """draccus' own encoding, as a `PreTrainedConfig` or as the class itself, less `tiny_backbones`."""
        if is_choice_type(declared_type):
            encoded = encode_choice(config, declared_type)
        else:
            encoded = encode_dataclass(config, declared_type)
        encoded.pop(TINY_BACKBONES)
        return encoded

    return config_class
