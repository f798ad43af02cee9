"""The reference itself as a backend: each function of the contract is :mod:`reference.oracle`'s
own answer, so it passes every case.  It measures what the oracle's harness costs
(``benchmarks/bench_oracle.py``), and shows the smallest complete backend::

    python -m reference oracle check --backend backends/reference_backend.py
"""

from reference.oracle import _reference_functions

globals().update(_reference_functions())
