"""The optimisation phase's public names in one import, for the commands, the studio and the
evaluation: the problem and its configuration, `optimize` and writing its result.

The work itself lives in modules that import one way: `problem` (vocabulary) ← the variants and
`once` ← `closed_loop` ← `dispatch` (`optimize`), and `result` (judging and writing the answer).
"""

from toolstudio.optimize.dispatch import optimize as optimize
from toolstudio.optimize.once import optimize_once as optimize_once
from toolstudio.optimize.problem import OptimizeConfig as OptimizeConfig
from toolstudio.optimize.problem import OptimizeError as OptimizeError
from toolstudio.optimize.problem import Problem as Problem
from toolstudio.optimize.problem import Solution as Solution
from toolstudio.optimize.problem import check_trajectory_limits as check_trajectory_limits
from toolstudio.optimize.problem import parse_trajectory as parse_trajectory
from toolstudio.optimize.problem import random_tool_images as random_tool_images
from toolstudio.optimize.result import judge as judge
from toolstudio.optimize.result import task_panel as task_panel
from toolstudio.optimize.result import warnings_for as warnings_for
from toolstudio.optimize.result import write_result as write_result
from toolstudio.optimize.variants import MODES as MODES
from toolstudio.optimize.variants import VARIANTS as VARIANTS
