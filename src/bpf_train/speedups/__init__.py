"""Speed patches of the training and evaluation passes; each gives the plain path's results.

:mod:`bpf_train.stages` applies all three to its trainers, and :mod:`bpf_train.evaluate` applies fast
decoding. Each one changes where the time goes, not what is computed: the generated tokens are the same, and
log-probabilities and gradients agree with the plain path up to float rounding. The tests under
``tests/bpf_train/speedups/`` check this; ``benchmarks/bench_decode.py`` and ``benchmarks/bench_lm_head.py``
measure the savings.

==========================  ==========================================================================
module                      what it does
==========================  ==========================================================================
:mod:`.generation`          GRPO reads each prompt once: one prefill per distinct prompt of a group
                            (:func:`~.generation.share_prompt_prefill`), and one forward/backward pass
                            over the prefix the rows of a training batch share
                            (:func:`~.generation.share_prompt_forward`); on any device
:mod:`.decoding`            CPU decoding: ``nn.Linear`` takes a few rows as ``(W @ x.T).T``, and the
                            KV cache appends in place (:func:`~.decoding.fast_decoding`); other devices
                            get ``generate`` unchanged
:mod:`.lm_head`             TRL's fused LM head projects only the labelled positions on a CPU, as it
                            does on CUDA (:func:`~.lm_head.labelled_positions_only`)
==========================  ==========================================================================
"""
