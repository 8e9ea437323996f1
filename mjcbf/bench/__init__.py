"""Benchmarks: ``mjcbf bench violations`` (how safe, how often active) and ``mjcbf bench speed``.

Each submodule provides ``add_arguments(parser)`` and ``run(args) -> int``.
"""

BENCHMARKS = ("violations", "speed", "rl")
