"""``orthoskill_bench``: the continual-learning benchmark of the OrthoSkill plugin, its studies and its
performance scripts, kept out of the policy plugin.

- the benchmark itself (``orthoskill-bench``, ``python -m orthoskill_bench``): :mod:`.config` (presets),
  :mod:`.data` (recorded demos), :mod:`.run` (one ``lerobot-train`` run per stage and method), :mod:`.evaluate`
  (sim rollouts and held-out losses), :mod:`.report`, the baselines' training entry points (:mod:`.regularizers`,
  :mod:`.lerobot_train_compat`) and the LIBERO split (:mod:`.libero`);
- :mod:`.fixtures`: the tiny offline bases and synthetic datasets that the tests, the demo and the benchmark build;
- :mod:`.demo` (``orthoskill-demo``): the method on two synthetic skills in a minute;
- :mod:`.perf`: speed and memory (``python -m orthoskill_bench.perf.<name>``, JSON under ``benchmarks/results``);
- :mod:`.studies`: the experiments behind the findings in docs/ (routing, learnability, BC ceiling).

Needs the ``[bench]`` extra (MuJoCo, rerun, matplotlib) except :mod:`.fixtures`, which the policy alone can use.
"""
