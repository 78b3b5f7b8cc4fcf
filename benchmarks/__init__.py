"""The benchmarks of torchrl-annopref, each a script: ``python benchmarks/bench_<name>.py``.

They import one another and the recipes as ``benchmarks.<module>`` and ``recipes.<module>``, importable through
the editable install of the checkout (``pip install -e .``); the wheel leaves this package out.
"""
