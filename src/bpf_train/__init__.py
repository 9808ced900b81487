"""Train embodied LLM controllers with SFT and GRPO (TRL), pruned with :mod:`bpf_prune` during training.

The flow of ``bpf-train run``: :mod:`~bpf_train.cli` parses the flags into a
:class:`~bpf_train.config.RunConfig`; :func:`bpf_train.run.run` prepares the run folder and calls the
stages; :mod:`~bpf_train.stages` trains SFT, then GRPO (and ptp+r's recovery), with the pruning events that
:mod:`~bpf_train.recipes` schedules; then :mod:`~bpf_train.evaluate` scores the final model.

=================================  =========================================================================
module                             what it holds
=================================  =========================================================================
:mod:`~bpf_train.cli`              the ``bpf-train`` command: run, sft, rl, eval, plot, export, bench
:mod:`~bpf_train.config`           :class:`~bpf_train.config.RunConfig`: one field per flag, YAML key and
                                   Python argument, in headed sections
:mod:`~bpf_train.presets`          named bundles of RunConfig settings (``--preset``)
:mod:`~bpf_train.run`              a whole run in its folder: stages in order, resumable, results.json
:mod:`~bpf_train.stages`           the SFT and GRPO stages on TRL's trainers, pruning as a callback
:mod:`~bpf_train.recipes`          the paper's arms as data: stages and pruning schedule of each recipe
:mod:`~bpf_train.data`             SFT pairs and RL prompts from the simulator, and their teachers
:mod:`~bpf_train.rewards`          GRPO rewards from the Gymnasium envs, in worker processes
:mod:`~bpf_train.evaluate`         control adaptability, decision accuracy and the cascade
:mod:`~bpf_train.models`           where models come from: the embedded SmolLM2, a folder, a hub id
:mod:`~bpf_train.plots`            reward curves and the Pareto figures
:mod:`~bpf_train.progress`         progress bars and the run's summary table
:mod:`~bpf_train.tracking`         evaluation scores to the trackers of ``report_to``
:mod:`~bpf_train.pages`            tables that scripts write into the docs pages between markers
:mod:`~bpf_train.speedups`         exact speed patches: shared prompt prefill, CPU decoding, CPU LM head
:mod:`~bpf_train.deploy`           llama.cpp: GGUF export, quantization, runner, benchmarks, cascade
:mod:`~bpf_train.study`            the schedule study (``python benchmarks/study.py``): arms, cascade,
                                   deployment table, report, plan
=================================  =========================================================================
"""
