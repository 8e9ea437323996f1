"""Benchmarks: ``mjcbf bench violations`` (how safe, how often active), ``speed``, ``rl`` and
``soak`` (10⁶ wrapped steps: violations and memory growth).

Each submodule provides ``add_arguments(parser)`` and ``run(args) -> int``.
"""

BENCHMARKS = ("violations", "speed", "rl", "soak")
