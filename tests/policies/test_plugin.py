"""LeRobot discovers the plugin through its own mechanism, with no extra flags."""

import importlib
import importlib.metadata
from dataclasses import dataclass

import draccus
from lerobot.configs import PreTrainedConfig


def test_distribution_name_is_discoverable():
    names = {d.metadata.get("Name") for d in importlib.metadata.distributions()}
    assert "lerobot_policy_orthoskill" in names


def test_register_third_party_plugins_registers_orthoskill():
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    assert "orthoskill" in PreTrainedConfig.get_known_choices()
    policy_cls = get_policy_class("orthoskill")
    assert policy_cls.__name__ == "OrthoSkillPolicy" and policy_cls.name == "orthoskill"
    config_cls = PreTrainedConfig.get_choice_class("orthoskill")
    processor_module = importlib.import_module(config_cls.__module__.replace("configuration_", "processor_"))
    assert callable(processor_module.make_orthoskill_pre_post_processors)


@dataclass
class _Pipeline:
    """Holds a policy choice field the way lerobot-train's TrainPipelineConfig does."""

    policy: PreTrainedConfig | None = None


def test_lerobot_train_parser_accepts_the_type():
    # The draccus choice parse lerobot-train does for --policy.type=orthoskill.
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    args = ["--policy.type=orthoskill", "--policy.lora_rank=8", "--policy.eps_head=0.999", "--policy.device=cpu"]
    cfg = draccus.parse(_Pipeline, args=args).policy
    assert cfg.type == "orthoskill" and cfg.lora_rank == 8 and cfg.eps_head == 0.999
