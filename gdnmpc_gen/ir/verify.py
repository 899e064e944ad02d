"""verify_procedure: a procedure's names, shapes, intents and control flow checked against
its program (kernels' declarations, the subroutines' signatures)."""

from __future__ import annotations



from .procedure import (_cond_names, Arg, Assign, Axpy, BoxCheck, Break, Call, Choose, Clamp, Copy, Damp, Dot, Fill,
    Freeze, GetRow, Horner, If, Invoke, Loop, MatMul, Procedure, Program, ProjectBox, PutRow,
    Return, Row, Setting, Solve, SPD, Transpose, Var, WRITE_FIELDS)


def verify_procedure(program: "Program", proc: Procedure) -> None:
    """Raise ValueError unless every name is declared (argument, local or `c.<field>` of a
    procedure that takes the state), shapes agree with the kernels' declarations and the
    statements' rules, only "write" procedures write the state, nothing writes an input,
    Break sits inside a Loop, and the body ends in a Return."""
    where = f"procedure {proc.name}"
    vars_: dict[str, Var] = {}
    intents: dict[str, Arg] = {}
    for a in proc.args:
        vars_[a.var.name] = a.var
        intents[a.var.name] = a
        if a.intent not in (("in", "out", "inout") if proc.internal else ("in", "out")):
            raise ValueError(f"{where}: bad intent {a.intent!r}")
    for v in proc.locals:
        if v.name in vars_:
            raise ValueError(f"{where}: {v.name} declared twice")
        vars_[v.name] = v
    if proc.state not in ("none", "read", "write"):
        raise ValueError(f"{where}: bad state {proc.state!r}")
    if proc.state != "none":
        for f in program.state:
            vars_["c." + f.var.name] = f.var
    aliases = {}

    def var(name) -> Var:
        if name in aliases:
            return aliases[name]
        if name not in vars_:
            raise ValueError(f"{where}: undeclared {name!r}")
        return vars_[name]

    def size(name) -> int:
        return program.size(var(name))

    def vector(name):
        if var(name).shape == ():
            raise ValueError(f"{where}: {name} is a scalar, a vector is needed")

    def scalar(op):
        if isinstance(op, Setting):
            program.setting(op.name)
        elif isinstance(op, str) and var(op).shape != ():
            raise ValueError(f"{where}: {op} is not a scalar")

    def written(name):
        v = var(name)
        if name in aliases:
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
            for f in WRITE_FIELDS.get(type(op), ()):
                if getattr(op, f) is not None:
                    written(getattr(op, f))
            if isinstance(op, Call):
                k = program.kernel(op.kernel)
                sig = k.inputs + k.outputs
                if len(op.args) != len(sig):
                    raise ValueError(f"{where}: {op.kernel} takes {len(sig)} arguments")
                for i, (name, t) in enumerate(zip(op.args, sig)):
                    if size(name) != t.size:
                        raise ValueError(f"{where}: {op.kernel} argument {t.name}: {name} has "
                                         f"{size(name)} elements, {t.size} declared")
                    if i >= len(k.inputs):
                        written(name)
                outs = op.args[len(k.inputs):]
                if len(set(outs)) != len(outs) or set(outs) & set(op.args[:len(k.inputs)]):
                    raise ValueError(f"{where}: {op.kernel}: outputs must not alias")
            elif isinstance(op, (Axpy, Copy)):
                srcs = (op.a, op.b) if isinstance(op, Axpy) else (op.src,)
                for n in (op.dst,) + srcs:
                    vector(n)
                    if size(n) != size(op.dst):
                        raise ValueError(f"{where}: size mismatch {op.dst} / {n}")
                if isinstance(op, Axpy):
                    scalar(op.alpha)
                    if op.b == op.dst:
                        raise ValueError(f"{where}: Axpy dst must not be b")
                elif op.src == op.dst:
                    raise ValueError(f"{where}: Copy onto itself")
            elif isinstance(op, Fill):
                vector(op.dst)
                if op.values and len(op.values) != size(op.dst):
                    raise ValueError(f"{where}: Fill {op.dst}: {len(op.values)} values")
            elif isinstance(op, SPD):
                n = int(round(size(op.A) ** 0.5))
                if n * n != size(op.A) or var(op.status).dtype != "int":
                    raise ValueError(f"{where}: SPD needs a square matrix and an int status")
            elif isinstance(op, Row):
                vector(op.dst)
                vector(op.src)
                if size(op.src) % size(op.dst) or size(op.src) < (2 if op.mean else 1) * size(op.dst):
                    raise ValueError(f"{where}: Row: {op.src} is not rows of size({op.dst})")
                scalar(op.index)
            elif isinstance(op, Horner):
                vector(op.dst)
                shape = var(op.coef).shape
                if len(shape) != 2 or program.dim(shape[0]) < 1 \
                        or program.dim(shape[1]) != size(op.dst):
                    raise ValueError(f"{where}: Horner: {op.coef} is not (rows, size of {op.dst})")
                scalar(op.t)
            elif isinstance(op, Dot):
                scalar(op.dst)
                if size(op.a) != size(op.b):
                    raise ValueError(f"{where}: Dot size mismatch")
            elif isinstance(op, Assign):
                scalar(op.dst)
                scalar(op.value)
                if op.factor is not None:
                    scalar(op.factor)
                if op.plus is not None:
                    scalar(op.plus)
            elif isinstance(op, Choose):
                cond(op.cond)
                if op.dst in vars_ or op.dst in aliases or size(op.a) != size(op.b):
                    raise ValueError(f"{where}: Choose {op.dst}: new name, equal sizes")
                aliases[op.dst] = var(op.a)
            elif isinstance(op, Clamp):
                if not size(op.lo) == size(op.hi) == size(op.dst):
                    raise ValueError(f"{where}: Clamp size mismatch")
            elif isinstance(op, ProjectBox):
                n = size(op.dst)
                if not size(op.src) == size(op.lo) == size(op.hi) == n or size(op.weight) != n * n:
                    raise ValueError(f"{where}: ProjectBox shapes")
                if op.src == op.dst:
                    raise ValueError(f"{where}: ProjectBox dst must not be src")
            elif isinstance(op, Freeze):
                if not size(op.value) == size(op.change) == size(op.lo) == size(op.hi) == size(op.dst):
                    raise ValueError(f"{where}: Freeze size mismatch")
            elif isinstance(op, BoxCheck):
                if size(op.lo) != size(op.hi) or var(op.status).dtype != "int":
                    raise ValueError(f"{where}: BoxCheck shapes")
            elif isinstance(op, Solve):
                n = int(round(size(op.A) ** 0.5))
                if n * n != size(op.A) or size(op.b) != size(op.x) or size(op.x) % n \
                        or var(op.status).dtype != "int":
                    raise ValueError(f"{where}: Solve shapes")
                if op.x in (op.A, op.b):
                    raise ValueError(f"{where}: Solve x must not be A or b")
            elif isinstance(op, MatMul):
                rows = op.rows
                if rows < 1 or size(op.a) % rows or size(op.dst) % rows:
                    raise ValueError(f"{where}: MatMul {op.dst}: {rows} rows do not divide a or dst")
                inner, cols = size(op.a) // rows, size(op.dst) // rows
                if size(op.b) != inner * cols:
                    raise ValueError(f"{where}: MatMul {op.dst}: b has {size(op.b)} elements, "
                                     f"{inner} x {cols} needed")
                if op.dst in (op.a, op.b):
                    raise ValueError(f"{where}: MatMul dst must not be a or b")
                if op.add is not None and size(op.add) != size(op.dst):
                    raise ValueError(f"{where}: MatMul add size mismatch")
            elif isinstance(op, Damp):
                n = int(round(size(op.dst) ** 0.5))
                if n * n != size(op.dst):
                    raise ValueError(f"{where}: Damp {op.dst}: {size(op.dst)} elements, not a square matrix")
            elif isinstance(op, Transpose):
                if op.rows < 1 or size(op.src) % op.rows or size(op.src) != size(op.dst) or op.dst == op.src:
                    raise ValueError(f"{where}: Transpose shapes")
            elif isinstance(op, (GetRow, PutRow)):
                block2 = op.src if isinstance(op, GetRow) else op.dst
                row = op.dst if isinstance(op, GetRow) else op.src
                shape = var(block2).shape
                if len(shape) != 2 or program.dim(shape[1]) != size(row):
                    raise ValueError(f"{where}: {type(op).__name__}: {block2} is not (rows, size of {row})")
                if var(op.index).shape != () or var(op.index).dtype == "real":
                    raise ValueError(f"{where}: {type(op).__name__} index {op.index} must be an integer scalar")
            elif isinstance(op, If):
                cond(op.cond)
                block(op.then, in_loop)
                block(op.orelse, in_loop)
            elif isinstance(op, Loop):
                if var(op.counter).dtype == "real":
                    raise ValueError(f"{where}: loop counter {op.counter} must be an integer")
                scalar(op.count)
                block(op.body, True)
            elif isinstance(op, Break):
                if not in_loop:
                    raise ValueError(f"{where}: Break outside a Loop")
            elif isinstance(op, Return):
                if isinstance(op.code, str):
                    if var(op.code).shape != () or var(op.code).dtype != "int":
                        raise ValueError(f"{where}: return code {op.code!r} is not an int scalar")
                elif not isinstance(op.code, int):
                    raise ValueError(f"{where}: return code {op.code!r}")
            elif isinstance(op, Invoke):
                try:
                    callee = program.procedure(op.proc)
                except KeyError:
                    raise ValueError(f"{where}: invokes unknown procedure {op.proc!r}") from None
                if not callee.internal:
                    raise ValueError(f"{where}: invokes {op.proc}, not an internal procedure")
                rank = {"none": 0, "read": 1, "write": 2}
                if rank[callee.state] > rank[proc.state]:
                    raise ValueError(f"{where}: invokes {op.proc} (state={callee.state!r}) with state={proc.state!r}")
                if len(op.args) != len(callee.args):
                    raise ValueError(f"{where}: {op.proc} takes {len(callee.args)} arguments, "
                                     f"{len(op.args)} given")
                outs = []
                for name, a in zip(op.args, callee.args):
                    v = var(name)
                    if (v.shape == ()) != (a.var.shape == ()) or size(name) != program.size(a.var) \
                            or v.shape == () and v.dtype != a.var.dtype:
                        raise ValueError(f"{where}: {op.proc} argument {a.var.name}: {name} does not match "
                                         f"its declaration")
                    if a.intent != "in":
                        written(name)
                        outs.append(name)
                if len(set(outs)) != len(outs):
                    raise ValueError(f"{where}: {op.proc}: out arguments must not alias")
                if op.status is not None:
                    if var(op.status).shape != () or var(op.status).dtype != "int":
                        raise ValueError(f"{where}: {op.proc} status {op.status} must be an int scalar")
            else:
                raise ValueError(f"{where}: unknown statement {op!r}")

    block(proc.body, False)
    if not proc.body or not isinstance(proc.body[-1], Return):
        raise ValueError(f"{where}: must end with a Return")
