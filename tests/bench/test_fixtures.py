"""The shared fixtures: the tiny bases' tokenizer knows every word of the bundled tasks' instructions."""

from lerobot_orthoskill_envs.spec import INSTRUCTIONS
from orthoskill_bench.fixtures.tiny_bases import SYNTHETIC_SKILLS, write_word_tokenizer


def test_tokenizer_has_no_unknown_word_in_any_bundled_instruction(tmp_path):
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(write_word_tokenizer(tmp_path))
    for text in [*INSTRUCTIONS.values(), *(skill["task"] for skill in SYNTHETIC_SKILLS.values())]:
        tokens = tokenizer.convert_ids_to_tokens(tokenizer(text)["input_ids"])
        assert tokenizer.unk_token not in tokens, (text, tokens)
