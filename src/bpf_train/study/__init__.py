"""The schedule study: every pruning schedule of the paper on both modules, the cascade and the deployment
table, resumable arm by arm (docs/study.md; its command line is ``python benchmarks/study.py``).

- :mod:`~bpf_train.study.settings`: the :class:`~bpf_train.study.settings.Study`, its arms and constants;
- :mod:`~bpf_train.study.arms`: train one arm, sharing the steps it has in common with others, and free it;
- :mod:`~bpf_train.study.cascade`: the decision -> MPC pairs, scored end to end and timed on llama.cpp;
- :mod:`~bpf_train.study.deploy`: the trained models' GGUF exports and deployment table;
- :mod:`~bpf_train.study.results`: the results files, written whole, read back by kind;
- :mod:`~bpf_train.study.report`: every table and figure, and the rule that decides the paper's ordering;
- :mod:`~bpf_train.study.plan`: what is left, with its commands and hours;
- :mod:`~bpf_train.study.cli`: ``main(argv)``, the command line.
"""
