"""The recipes of torchrl-annopref: the training script, its parts and the benchmarks' commands.

Run a recipe as a script from the checkout (``python recipes/sac_annopref.py preset=quick``); its modules import
one another as ``recipes.<module>``, which the editable install of the checkout (``pip install -e .``) makes
importable from anywhere (benchmarks/ and tests/ import them so). The wheel leaves this package out: it ships
the library, ``torchrl_annopref``, alone.
"""
