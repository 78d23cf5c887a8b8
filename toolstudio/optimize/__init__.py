"""The optimisation phase: tool and trajectory optimised through Tool-Net for a layout's tasks.

`from toolstudio.optimize import optimize, OptimizeConfig, Problem, write_result` gives the
public names; they load on first use, so importing a light module
of the package (`state`, `reach`) does not load torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_PROBLEM = "toolstudio.optimize.problem"
_LAZY = {
    "optimize": "toolstudio.optimize.dispatch",
    "optimize_once": "toolstudio.optimize.once",
    "judge": "toolstudio.optimize.result",
    "write_result": "toolstudio.optimize.result",
    **dict.fromkeys(("MODES", "VARIANTS"), "toolstudio.optimize.variants"),
    **dict.fromkeys(("OptimizeConfig", "OptimizeError", "Problem", "Solution"), _PROBLEM),
    **dict.fromkeys(("parse_trajectory", "random_tool_images"), _PROBLEM),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'toolstudio.optimize' has no attribute {name!r}")
