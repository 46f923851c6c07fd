"""``lerobot-train`` for PEFT methods other than LoRA on LeRobot 0.6.1.

LeRobot 0.6.1 copies every field of its ``--peft`` config into the PEFT config it builds, and ``r`` always has
a value (16), so ``--peft.method_type=OSF`` fails with ``TypeError: OSFConfig.__init__() got an unexpected
keyword argument 'r'`` (``r`` is a LoRA-family field; ``draccus`` cannot set it to None). This entry point
drops the keys the chosen PEFT config class does not have, then runs LeRobot's own ``lerobot-train`` main,
unchanged otherwise. The benchmark uses it for its ``peft_osf`` stages only.

    python -m orthoskill_bench.lerobot_train_compat --policy.path=… --peft.method_type=OSF …
"""

from __future__ import annotations

import dataclasses


def drop_foreign_peft_keys() -> None:
    from lerobot.policies.pretrained import PreTrainedPolicy
    from peft.mapping import PEFT_TYPE_TO_CONFIG_MAPPING

    original = PreTrainedPolicy._preprocess_peft_cli_overrides
    if getattr(original, "_orthoskill_compat", False):
        return

    def preprocess(self, cli_overrides, peft_method_type):
        overrides = original(self, cli_overrides, peft_method_type)
        known = {f.name for f in dataclasses.fields(PEFT_TYPE_TO_CONFIG_MAPPING[peft_method_type])}
        return {k: v for k, v in overrides.items() if k in known}

    preprocess._orthoskill_compat = True  # type: ignore[attr-defined]
    PreTrainedPolicy._preprocess_peft_cli_overrides = preprocess


def main() -> None:
    drop_foreign_peft_keys()
    from lerobot.scripts.lerobot_train import main as lerobot_train_main

    lerobot_train_main()


if __name__ == "__main__":
    main()
