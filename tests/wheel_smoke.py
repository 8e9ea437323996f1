"""The installed wheel runs the README's first Python example (``make wheel-check``).

Run as ``python -I tests/wheel_smoke.py README.md`` by the venv the wheel was installed into,
from a folder outside the checkout: ``mjcbf`` must come from that venv, not from the source tree.
The example is read from the README itself, so this check never drifts from it.
"""

from __future__ import annotations

import re
import sys
from importlib.metadata import version
from pathlib import Path


def first_example(readme: Path) -> str:
    """The first ```python block of ``readme`` (the wrapper filtering a PD's actions)."""
    blocks = re.findall(r"```python\n(.*?)```", readme.read_text(encoding="utf-8"), flags=re.S)
    if not blocks or "SafeActionWrapper" not in blocks[0]:
        raise SystemExit(f"{readme}: the first Python example no longer filters an action")
    return str(blocks[0])


def main(readme: Path) -> None:
    import mjcbf

    checkout = readme.resolve().parent
    installed = Path(mjcbf.__file__).resolve()
    if installed.is_relative_to(checkout):
        raise SystemExit(f"mjcbf was imported from the checkout ({installed}), not the wheel")
    if mjcbf.__version__ != version("mjcbf"):
        raise SystemExit(f"mjcbf.__version__ {mjcbf.__version__} != {version('mjcbf')}")
    exec(compile(first_example(readme), str(readme), "exec"), {"__name__": "readme"})
    print(f"wheel smoke: mjcbf {mjcbf.__version__} from {installed.parent}: README example ran")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
