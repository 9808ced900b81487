"""The schedule study's command line: ``python benchmarks/study.py {plan,run,cascade,deploy,report} --help``.

The study lives in :mod:`bpf_train.study`; docs/study.md is its page (what it asks, how to run it, its tables).
"""

from bpf_train.study.cli import main

if __name__ == "__main__":
    main()
