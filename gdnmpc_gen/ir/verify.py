"""verify_procedure: a procedure's names, shapes, intents and control flow checked against
its program (kernels' declarations, the subroutines' signatures). The shapes are each
statement's own rule (`shape`, ir/ops.py), run on a `Shapes` of the procedure."""

from __future__ import annotations

from .ops import (_cond_names, _Op, Break, Call, Choose, If, Invoke, Loop, Return, Setting)
from .procedure import (Arg, Procedure, Program, Var)


class Shapes:
    """A procedure's declarations as the statements' shape rules read them: `var`, `size`,
    `dim`, `vector`, `scalar`, and `fail` (a ValueError naming the procedure). Anything
    that needs a statement's dimensions asks `op.shape(Shapes(program, proc))`."""

    def __init__(self, program: Program, proc: Procedure):
        self.program, self.proc = program, proc
        self.where = f"procedure {proc.name}"
        self.vars: dict[str, Var] = {}
        self.aliases: dict[str, Var] = {}
        for a in proc.args:
            self.vars[a.var.name] = a.var
        for v in proc.locals:
            if v.name in self.vars:
                self.fail(f"{v.name} declared twice")
            self.vars[v.name] = v
        if proc.state != "none":
            for f in program.state:
                self.vars["c." + f.var.name] = f.var

    def fail(self, message: str):
        raise ValueError(f"{self.where}: {message}")

    def var(self, name) -> Var:
        if name in self.aliases:
            return self.aliases[name]
        if name not in self.vars:
            self.fail(f"undeclared {name!r}")
        return self.vars[name]

    def size(self, name) -> int:
        return self.program.size(self.var(name))

    def dim(self, d) -> int:
        return self.program.dim(d)

    def vector(self, name):
        if self.var(name).shape == ():
            self.fail(f"{name} is a scalar, a vector is needed")

    def scalar(self, op):
        if isinstance(op, Setting):
            self.program.setting(op.name)
        elif isinstance(op, str) and self.var(op).shape != ():
            self.fail(f"{op} is not a scalar")


def verify_procedure(program: "Program", proc: Procedure) -> None:
    """Raise ValueError unless every name is declared (argument, local or `c.<field>` of a
    procedure that takes the state), shapes agree with the kernels' declarations and the
    statements' rules, only "write" procedures write the state, nothing writes an input,
    Break sits inside a Loop, and the body ends in a Return."""
    where = f"procedure {proc.name}"
    intents: dict[str, Arg] = {}
    for a in proc.args:
        intents[a.var.name] = a
        if a.intent not in (("in", "out", "inout") if proc.internal else ("in", "out")):
            raise ValueError(f"{where}: bad intent {a.intent!r}")
    s = Shapes(program, proc)
    if proc.state not in ("none", "read", "write"):
        raise ValueError(f"{where}: bad state {proc.state!r}")
    var = s.var

    def written(name):
        v = var(name)
        if name in s.aliases:
            raise ValueError(f"{where}: {name} is an alias, read-only")
        if name.startswith("c.") and proc.state != "write":
            raise ValueError(f"{where}: writes {name} without state='write'")
        a = intents.get(name)
        if a is not None and a.intent == "in":
            raise ValueError(f"{where}: writes input {name}")
        return v

    def cond(c):
        for n, role in _cond_names(c):
            if role == "present":
                if n not in intents or not intents[n].optional:
                    raise ValueError(f"{where}: Present({n}) of a non-optional argument")
            else:
                var(n)

    def block(ops, in_loop):
        for op in ops:
            if not isinstance(op, _Op):
                raise ValueError(f"{where}: unknown statement {op!r}")
            for f in op.WRITES:
                if getattr(op, f) is not None:
                    written(getattr(op, f))
            if isinstance(op, Invoke):  # which procedure, before its signature
                try:
                    callee = program.procedure(op.proc)
                except KeyError:
                    raise ValueError(f"{where}: invokes unknown procedure {op.proc!r}") from None
                if not callee.internal:
                    raise ValueError(f"{where}: invokes {op.proc}, not an internal procedure")
                rank = {"none": 0, "read": 1, "write": 2}
                if rank[callee.state] > rank[proc.state]:
                    raise ValueError(f"{where}: invokes {op.proc} (state={callee.state!r}) with state={proc.state!r}")
            elif isinstance(op, Choose):
                cond(op.cond)
                if op.dst in s.vars or op.dst in s.aliases:
                    raise ValueError(f"{where}: Choose {op.dst}: new name, equal sizes")
            dims = op.shape(s)  # the statement's own rule
            if isinstance(op, Choose):
                s.aliases[op.dst] = var(op.a)
            elif isinstance(op, Call):
                outs = op.args[dims["inputs"]:]
                for name in outs:
                    written(name)
                if len(set(outs)) != len(outs) or set(outs) & set(op.args[:dims["inputs"]]):
                    raise ValueError(f"{where}: {op.kernel}: outputs must not alias")
            elif isinstance(op, If):
                cond(op.cond)
                block(op.then, in_loop)
                block(op.orelse, in_loop)
            elif isinstance(op, Loop):
                block(op.body, True)
            elif isinstance(op, Break):
                if not in_loop:
                    raise ValueError(f"{where}: Break outside a Loop")
            elif isinstance(op, Invoke):
                outs = [name for name, a in zip(op.args, callee.args) if a.intent != "in"]
                for name in outs:
                    written(name)
                if len(set(outs)) != len(outs):
                    raise ValueError(f"{where}: {op.proc}: out arguments must not alias")

    block(proc.body, False)
    if not proc.body or not isinstance(proc.body[-1], Return):
        raise ValueError(f"{where}: must end with a Return")
