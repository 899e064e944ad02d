"""What the C and Python printers of an `ir.Procedure` share: name resolution (arguments,
locals, aliases, `c.<field>`), scalar types, and the walk over the statements. A target
subclasses `ProcPrinter` and says how each statement and condition reads in its language.
"""

from __future__ import annotations

from .. import ir


class ProcPrinter:
    indent_unit = "    "

    def __init__(self, program: ir.Program, proc: ir.Procedure):
        self.program, self.proc = program, proc
        self.vars: dict[str, ir.Var] = {a.var.name: a.var for a in proc.args}
        self.vars.update({v.name: v for v in proc.locals})
        self.vars.update({"c." + f.var.name: f.var for f in program.state})
        self.args = {a.var.name: a for a in proc.args}
        self.aliases: dict[str, ir.Var] = {}
        for op in walk(proc.body):
            if isinstance(op, ir.Choose):
                self.aliases[op.dst] = self.vars[op.a]
        self.used = used_names(proc)
        self.shapes = ir.Shapes(program, proc)
        self.shapes.aliases = self.aliases

    # names and types --------------------------------------------------------------------
    def var(self, name: str) -> ir.Var:
        return self.aliases.get(name) or self.vars[name]

    def size(self, name: str) -> int:
        return self.program.size(self.var(name))

    def dims(self, op) -> dict:
        """A statement's dimensions (MatMul's rows, inner, cols; ...) by its own shape rule."""
        return op.shape(self.shapes)

    def dtype(self, op) -> str:
        if isinstance(op, str):
            return self.var(op).dtype
        return "real"

    def is_state(self, name: str) -> bool:
        return name.startswith("c.")

    def is_out_scalar(self, name: str) -> bool:
        a = self.args.get(name)
        return a is not None and a.intent != "in" and a.var.shape == ()

    # the walk ---------------------------------------------------------------------------
    def lines(self, ops, depth: int = 1) -> list[str]:
        out: list[str] = []
        pad = self.indent_unit * depth
        for op in ops:
            method = getattr(self, "op_" + type(op).__name__)
            out += [pad + line for line in method(op, depth)]
        return out


walk = ir.walk


def used_names(proc: ir.Procedure) -> set[str]:
    """Every name a statement or condition of the body reads or writes."""
    return ir.names(proc.body)


def needs(proc: ir.Procedure, *kinds: type) -> bool:
    return any(isinstance(op, kinds) for op in walk(proc.body))
