"""The language-neutral program every emitter renders: kernels (`kernel`: straight-line and
series kernels, their verification and counts), procedures (`ops`: the statements, each
with its declaration; `procedure`: Var, Procedure, Program; `verify`: verify_procedure),
IR-to-IR passes (`passes`) and forward differentiation of a series kernel (`ad`). Nothing
here knows SymPy."""

from __future__ import annotations

from .kernel import *  # noqa: F401,F403 - one namespace, `ir.Lin`, `ir.Procedure`, ...
from .ops import *  # noqa: F401,F403
from .procedure import *  # noqa: F401,F403
from .verify import *  # noqa: F401,F403
from .passes import *  # noqa: F401,F403
from .ad import *  # noqa: F401,F403
from .kernel import _operands, _reads  # noqa: F401 - used by the passes and the tests
from .ops import _cond_names  # noqa: F401
