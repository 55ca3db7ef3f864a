"""OpenSCENARIO XML files as case sets: ParameterValueDistributions in, case frames out.

A variation file (``<ParameterValueDistribution>``, OpenSCENARIO 1.1/1.2) names a
template (``<ScenarioFile filepath=...>``, relative to the variation file) and either

* ``<Deterministic>``: per parameter a ``DistributionRange`` (``lower``, ``lower +
  step``, ... up to ``upper`` inclusive) or a ``DistributionSet`` (its elements), and
  ``DeterministicMultiParameterDistribution`` value sets; the cases are their
  Cartesian product (:func:`load`);
* ``<Stochastic>``: per parameter a distribution, read into a
  :class:`jaxcutin.distributions.Distribution` (:func:`load_stochastic`).

Parameters the file does not vary take the template's ``ParameterDeclaration`` value.
Each combination is then checked against the template's ``ValueConstraint``\\ s: a
parameter's ``ConstraintGroup``\\ s are alternatives (one must hold), the constraints
inside a group must all hold; constraint values may be ``${...}`` expressions of other
parameters (:func:`evaluate`). Combinations outside them are dropped and counted per
parameter (the catalogue's own comment: "these combinations are discarded by a
scenario generator by comparing the values to the constraints").

Every error is a :class:`XoscError` (a ``ValueError``) with one line naming the file
and the element or parameter.
"""

from __future__ import annotations

import itertools
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd


class XoscError(ValueError):
    """Bad OpenSCENARIO input: one line naming the file and what is wrong."""


# ---- expressions ---------------------------------------------------------------------

_TOKEN = re.compile(r"\s*(?:(\d+\.\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?|\d+(?:[eE][-+]?\d+)?)"
                    r"|\$([A-Za-z_][A-Za-z0-9_]*)|([A-Za-z_]+)|(==|!=|<=|>=|&&|\|\||[-+*/%(),<>!]))")
_FUNCS = {"round": np.round, "floor": np.floor, "ceil": np.ceil, "sqrt": np.sqrt,
          "pow": np.power, "abs": np.abs}


def evaluate(expr: str, values: dict, where: str = "expression"):
    """The value of an OpenSCENARIO expression ``${...}`` (the part inside the braces)
    over ``values`` (``{parameter: number or numpy array}``): numbers, ``$Name``,
    ``+ - * / %``, unary ``-``, parentheses, comparisons, ``and``/``or``/``not`` and
    ``round, floor, ceil, sqrt, pow``; numpy arrays broadcast (one value per case)."""
    tokens, pos = [], 0
    text = expr.strip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            raise XoscError(f"{where}: cannot read {expr!r} at {text[pos:]!r}")
        pos = m.end()
        num, par, name, op = m.groups()
        if num is not None:
            tokens.append(("num", float(num)))
        elif par is not None:
            tokens.append(("par", par))
        elif name is not None:
            tokens.append(("name", name))
        elif op is not None:
            tokens.append(("op", op))
    i = 0

    def peek():
        return tokens[i] if i < len(tokens) else (None, None)

    def take(kind=None, val=None):
        nonlocal i
        t = peek()
        if t[0] is None or (kind and t[0] != kind) or (val and t[1] != val):
            raise XoscError(f"{where}: cannot read {expr!r}")
        i += 1
        return t

    def atom():
        kind, val = peek()
        if kind == "num":
            take()
            return val
        if kind == "par":
            take()
            if val not in values:
                raise XoscError(f"{where}: {expr!r} reads ${val}, which is not declared")
            v = values[val]
            if isinstance(v, str) or (isinstance(v, np.ndarray) and v.dtype.kind in "OUS"):
                raise XoscError(f"{where}: {expr!r} reads ${val}, which is not a number")
            return v
        if kind == "name" and val in ("not",):
            take()
            return np.logical_not(unary())
        if kind == "name" and val in ("true", "false"):
            take()
            return val == "true"
        if kind == "name":
            take()
            if val not in _FUNCS:
                raise XoscError(f"{where}: unknown function {val!r} in {expr!r}")
            take("op", "(")
            args = [disj()]
            while peek() == ("op", ","):
                take()
                args.append(disj())
            take("op", ")")
            return _FUNCS[val](*args)
        if (kind, val) == ("op", "("):
            take()
            v = disj()
            take("op", ")")
            return v
        raise XoscError(f"{where}: cannot read {expr!r}")

    def unary():
        if peek() == ("op", "-"):
            take()
            return -unary()
        if peek() == ("op", "+"):
            take()
            return unary()
        if peek() == ("op", "!"):
            take()
            return np.logical_not(unary())
        return atom()

    def term():
        v = unary()
        while peek()[0] == "op" and peek()[1] in "*/%":
            op = take()[1]
            r = unary()
            v = v * r if op == "*" else v / r if op == "/" else np.fmod(v, r)
        return v

    def arith():
        v = term()
        while peek()[0] == "op" and peek()[1] in ("+", "-"):
            op = take()[1]
            r = term()
            v = v + r if op == "+" else v - r
        return v

    cmp_ops = {"<": np.less, ">": np.greater, "<=": np.less_equal, ">=": np.greater_equal,
               "==": np.equal, "!=": np.not_equal}

    def comparison():
        v = arith()
        while peek()[0] == "op" and peek()[1] in cmp_ops:
            op = take()[1]
            v = cmp_ops[op](v, arith())
        return v

    def conj():
        v = comparison()
        while peek() in (("name", "and"), ("op", "&&")):
            take()
            v = np.logical_and(v, comparison())
        return v

    def disj():
        v = conj()
        while peek() in (("name", "or"), ("op", "||")):
            take()
            v = np.logical_or(v, conj())
        return v

    out = disj()
    if i != len(tokens):
        raise XoscError(f"{where}: cannot read {expr!r}")
    return out


def resolve(text: str, values: dict, where: str):
    """An attribute's value: ``$Name`` (a parameter), ``${...}`` (an expression) or the
    literal text."""
    t = text.strip()
    if t.startswith("${") and t.endswith("}"):
        return evaluate(t[2:-1], values, where)
    if t.startswith("$"):
        name = t[1:]
        if name not in values:
            raise XoscError(f"{where}: ${name} is not declared")
        return values[name]
    return t


# ---- files ---------------------------------------------------------------------------


def _parse(path: Path, what: str) -> ET.Element:
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise XoscError(f"{what} {str(path)!r}: no such file") from None
    except (ET.ParseError, UnicodeDecodeError) as e:
        raise XoscError(f"{what} {str(path)!r} is not OpenSCENARIO (not XML: {e})") from None
    except OSError as e:
        raise XoscError(f"{what} {str(path)!r} cannot be read: {e.strerror or e}") from None
    if root.tag != "OpenSCENARIO":
        raise XoscError(f"{what} {str(path)!r} is not OpenSCENARIO (its root element is "
                        f"<{root.tag}>)")
    return root


@dataclass
class Declaration:
    """A template's ``ParameterDeclaration``: its type, default and constraint groups
    (each a list of ``(rule, value text)``)."""

    name: str
    type: str
    value: str
    groups: list[list[tuple[str, str]]] = field(default_factory=list)

    def describe(self) -> str:
        sym = {"greaterThan": ">", "lessThan": "<", "greaterOrEqual": ">=",
               "lessOrEqual": "<=", "equalTo": "==", "notEqualTo": "!="}
        parts = [" and ".join(f"{sym.get(r, r)} {v}" for r, v in g) for g in self.groups]
        return f"{self.name} " + " or ".join(f"({p})" if len(self.groups) > 1 else p
                                              for p in parts)


NUMERIC_TYPES = ("double", "integer", "int", "unsignedInt", "unsignedShort", "float")


def declarations(root: ET.Element, where: str) -> dict[str, Declaration]:
    out = {}
    block = root.find("ParameterDeclarations")
    for d in ([] if block is None else block.findall("ParameterDeclaration")):
        name = d.get("name")
        if not name:
            raise XoscError(f"{where}: a ParameterDeclaration has no name")
        groups = [[(c.get("rule", ""), c.get("value", "")) for c in g.findall("ValueConstraint")]
                  for g in d.findall("ConstraintGroup")]
        out[name] = Declaration(name, d.get("parameterType", "string"), d.get("value", ""),
                                [g for g in groups if g])
    return out


def _number(text: str, where: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise XoscError(f"{where}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise XoscError(f"{where}: {text!r} is not a finite number")
    return v


def _value(text: str, decl: Declaration | None, where: str):
    """A parameter's value as its declared type gives it (numbers for numeric types)."""
    if decl is not None and decl.type in NUMERIC_TYPES:
        v = _number(text, where)
        if decl.type != "double" and decl.type != "float" and v != int(v):
            raise XoscError(f"{where}: {text!r} is not an integer ({decl.name} is "
                            f"{decl.type})")
        return v
    return text


def _range_values(el: ET.Element, where: str) -> list[float]:
    step = _number(el.get("stepWidth"), f"{where} stepWidth")
    rng = el.find("Range")
    if rng is None:
        raise XoscError(f"{where}: DistributionRange has no Range")
    lo = _number(rng.get("lowerLimit"), f"{where} lowerLimit")
    hi = _number(rng.get("upperLimit"), f"{where} upperLimit")
    if step <= 0 or hi < lo:
        raise XoscError(f"{where}: DistributionRange needs stepWidth > 0 and lowerLimit <= "
                        f"upperLimit; got {step:g}, [{lo:g}, {hi:g}]")
    n = int(math.floor((hi - lo) / step + 1e-9)) + 1
    if n > 1_000_000:
        raise XoscError(f"{where}: DistributionRange gives {n:,} values (at most 1,000,000)")
    return [lo + i * step for i in range(n)]


DETERMINISTIC_SINGLE = ("DistributionRange", "DistributionSet")
STOCHASTIC = ("NormalDistribution", "UniformDistribution", "LogNormalDistribution",
              "PoissonDistribution", "Histogram", "ProbabilityDistributionSet")


@dataclass
class Variation:
    """A variation file read: its template, the template's declarations, and the cases."""

    path: Path
    template: Path
    declarations: dict[str, Declaration]
    varied: list[str]
    combinations: int
    cases: pd.DataFrame  # every kept combination, one column per template parameter
    dropped: dict[str, int]  # parameter -> combinations failing its constraints
    dropped_total: int
    filtered: dict[str, int] = field(default_factory=dict)  # --only-supported
    kind: str = "deterministic"

    def report(self) -> list[str]:
        lines = [f"{self.path.name}: template {self.template.name}, parameters varied: "
                 f"{', '.join(self.varied)}",
                 f"{'draws' if self.kind == 'stochastic' else 'combinations'} "
                 f"{self.combinations:,}, dropped by the template's constraints "
                 f"{self.dropped_total:,}, run {len(self.cases):,}"]
        for name, n in self.dropped.items():
            if n:
                lines.append(f"  {n:,} outside {self.declarations[name].describe()}")
        for name, n in self.filtered.items():
            lines.append(f"  {n:,} filtered (--only-supported): {name} not at its template "
                         f"value")
        return lines


def _open_variation(path, flag: str = "--cases") -> tuple[Path, ET.Element, Path, ET.Element,
                                                             dict]:
    path = Path(path)
    root = _parse(path, flag)
    pvd = root.find("ParameterValueDistribution")
    if pvd is None:
        raise XoscError(f"{flag} {str(path)!r} has no ParameterValueDistribution (a "
                        "variation file has one)")
    sf = pvd.find("ScenarioFile")
    if sf is None or not sf.get("filepath"):
        raise XoscError(f"{flag} {str(path)!r}: ParameterValueDistribution has no "
                        "ScenarioFile filepath")
    template = (path.parent / sf.get("filepath")).resolve()
    if not template.is_file():
        raise XoscError(f"{flag} {str(path)!r}: its template {sf.get('filepath')!r} cannot "
                        f"be found (looked for {str(template)!r})")
    troot = _parse(template, "template")
    decls = declarations(troot, f"template {template.name}")
    return path, pvd, template, troot, decls


def load(path, scenario=None, only_supported: bool = False) -> Variation:
    """Read a Deterministic variation file: every combination of its distributions,
    the template's defaults for the rest, the template's constraints applied.

    ``scenario``: a :class:`~jaxcutin.scenarios.base.Scenario` whose ``case_columns`` are
    the parameters it can represent; a template parameter it does not know is refused
    (one line naming them) or, with ``only_supported``, the combinations where it is not
    at its template value are filtered out (counted)."""
    path, pvd, template, troot, decls = _open_variation(path)
    where = f"--cases {path.name}"
    det = pvd.find("Deterministic")
    if det is None:
        if pvd.find("Stochastic") is not None:  # numberOfTestRuns draws of randomSeed
            st = load_stochastic(path)
            return _finish(path, template, decls, list(st.families), st.sample(), scenario,
                           only_supported, kind="stochastic")
        raise XoscError(f"{where}: ParameterValueDistribution has neither Deterministic nor "
                        "Stochastic")
    axes: list[tuple[list[str], list[tuple]]] = []
    varied: list[str] = []
    for el in det:
        if not isinstance(el.tag, str):
            continue
        if el.tag == "DeterministicSingleParameterDistribution":
            name = el.get("parameterName", "")
            w = f"{where}: {name}"
            if name not in decls:
                raise XoscError(f"{w}: parameter not declared in the template {template.name}")
            kids = [k for k in el if isinstance(k.tag, str)]
            if len(kids) != 1 or kids[0].tag not in DETERMINISTIC_SINGLE:
                tag = kids[0].tag if kids else "nothing"
                raise XoscError(f"{w}: unsupported distribution element <{tag}> (supported: "
                                f"{', '.join(DETERMINISTIC_SINGLE)})")
            k = kids[0]
            if k.tag == "DistributionRange":
                vals = _range_values(k, w)
                if decls[name].type not in NUMERIC_TYPES:
                    raise XoscError(f"{w}: a DistributionRange for a {decls[name].type} "
                                    "parameter")
            else:
                vals = [_value(e.get("value", ""), decls[name], w) for e in k.findall("Element")]
                if not vals:
                    raise XoscError(f"{w}: DistributionSet has no Element")
            axes.append(([name], [(v,) for v in vals]))
            varied.append(name)
        elif el.tag == "DeterministicMultiParameterDistribution":
            vsd = el.find("ValueSetDistribution")
            if vsd is None:
                raise XoscError(f"{where}: DeterministicMultiParameterDistribution without "
                                "ValueSetDistribution")
            sets = []
            names = None
            for s in vsd.findall("ParameterValueSet"):
                assign = [(a.get("parameterRef", ""), a.get("value", ""))
                          for a in s.findall("ParameterAssignment")]
                these = [a for a, _ in assign]
                for a in these:
                    if a not in decls:
                        raise XoscError(f"{where}: {a}: parameter not declared in the template "
                                        f"{template.name}")
                if names is None:
                    names = these
                elif sorted(these) != sorted(names):
                    raise XoscError(f"{where}: ParameterValueSets assign different parameters")
                d = dict(assign)
                sets.append(tuple(_value(d[n], decls[n], f"{where}: {n}") for n in names))
            if not sets:
                raise XoscError(f"{where}: ValueSetDistribution has no ParameterValueSet")
            axes.append((names, sets))
            varied += names
        else:
            raise XoscError(f"{where}: unsupported distribution element <{el.tag}>")
    dup = sorted({n for n in varied if varied.count(n) > 1})
    if dup:
        raise XoscError(f"{where}: parameter(s) {dup} varied twice")
    names = [n for names, _ in axes for n in names]
    rows = [sum(combo, ()) for combo in itertools.product(*(vals for _, vals in axes))]
    frame = pd.DataFrame(rows, columns=names)
    for name, d in decls.items():  # the template's defaults for the rest
        if name not in frame.columns:
            frame[name] = _value(d.value, d, f"template {template.name}: {name}")
    frame = frame[list(decls)]
    return _finish(path, template, decls, varied, frame, scenario, only_supported)


def _finish(path, template, decls, varied, frame, scenario, only_supported,
            kind="deterministic") -> Variation:
    n = len(frame)
    values = {}
    for c in frame.columns:
        col = frame[c].to_numpy()
        values[c] = col.astype(np.float64) if decls[c].type in NUMERIC_TYPES else col.astype(str)
    ok = np.ones(n, dtype=bool)
    dropped = {}
    for name, d in decls.items():
        if not d.groups:
            continue
        good = constraint_mask(d, values, f"template {template.name}: {name}")
        dropped[name] = int((~good).sum())
        ok &= good
    dropped_total = int(n - ok.sum())
    filtered = {}
    if scenario is not None:
        unknown = [c for c in decls if c not in scenario.case_columns]
        if unknown and not only_supported:
            raise XoscError(f"--cases {path.name}: {scenario.name} cannot represent "
                            f"parameter(s) {', '.join(unknown)} (--only-supported keeps the "
                            "combinations where they are at their template values)")
        for name in unknown:
            default = _value(decls[name].value, decls[name], name)
            keep = frame[name].to_numpy() == default
            filtered[name] = int((ok & ~keep).sum())
            ok &= keep
    cases = frame[ok].reset_index(drop=True)
    if scenario is not None:
        cases = cases[list(scenario.case_columns)]
    return Variation(path, template, decls, varied, n, cases, dropped, dropped_total,
                     filtered, kind)


def constraint_mask(d: Declaration, values: dict, where: str) -> np.ndarray:
    """Which combinations satisfy a parameter's constraints: any group, all in a group."""
    x = values[d.name]
    numeric = d.type in NUMERIC_TYPES
    any_ok = np.zeros(len(x), dtype=bool)
    for group in d.groups:
        all_ok = np.ones(len(x), dtype=bool)
        for rule, text in group:
            ref = resolve(text, values, f"{where} ValueConstraint")
            if numeric:
                if isinstance(ref, str):
                    ref = _number(ref, f"{where} ValueConstraint")
                ref = np.asarray(ref, dtype=np.float64)
            else:
                ref = np.asarray(ref).astype(str)
            ops = {"greaterThan": np.greater, "lessThan": np.less,
                   "greaterOrEqual": np.greater_equal, "lessOrEqual": np.less_equal,
                   "equalTo": np.equal, "notEqualTo": np.not_equal}
            if rule not in ops or (not numeric and rule not in ("equalTo", "notEqualTo")):
                raise XoscError(f"{where}: unsupported ValueConstraint rule {rule!r}")
            all_ok &= ops[rule](x, ref)
        any_ok |= all_ok
    return any_ok


# ---- the scenario a template describes -------------------------------------------------

def scenario_for(template_params, registry=None) -> str | None:
    """The registered scenario whose case columns are exactly the template's parameters
    (the scenario written for that template), else the one sharing the most; None if
    none shares any."""
    from . import scenarios

    registry = registry or scenarios.REGISTRY
    params = set(template_params)
    best, score = None, 0
    for name, scn in registry.items():
        shared = len(params & set(scn.case_columns))
        if shared > score:
            best, score = name, shared
    return best


def read_concrete(path) -> dict:
    """A concrete scenario's ParameterDeclarations as ``{name: value}`` (numbers for
    numeric types): what :mod:`jaxcutin.export` wrote for a case."""
    path = Path(path)
    root = _parse(path, "scenario")
    decls = declarations(root, path.name)
    return {n: _value(d.value, d, f"{path.name}: {n}") for n, d in decls.items()}


def for_sweep(a) -> Variation | None:
    """``jaxcutin sweep --cases FILE.xosc``: the variation file's cases (None for a CSV).
    The scenario is the template's (:func:`scenario_for`) unless ``--scenario`` names
    another than the default; its report lines say how many combinations were dropped."""
    from . import scenarios

    path = getattr(a, "cases", None)
    if not path or not str(path).lower().endswith(".xosc"):
        if getattr(a, "only_supported", False):
            raise XoscError("--only-supported is for --cases FILE.xosc")
        return None
    _, _, template, _, decls = _open_variation(path)
    if a.scenario == "cut_in":  # the default: the template says which
        name = scenario_for(decls)
        if name is None:
            raise XoscError(f"--cases {Path(path).name}: no scenario knows the parameters of "
                            f"its template {template.name} ({', '.join(decls)})")
        a.scenario = name
    return load(path, scenarios.get(a.scenario), getattr(a, "only_supported", False))


# ---- Stochastic: distributions -----------------------------------------------------------


def _range_of(el: ET.Element, where: str, required: bool = False):
    r = el.find("Range")
    if r is None:
        if required:
            raise XoscError(f"{where}: <{el.tag}> needs a Range")
        return None, None
    lo = _number(r.get("lowerLimit"), f"{where} lowerLimit")
    hi = _number(r.get("upperLimit"), f"{where} upperLimit")
    if not lo < hi:
        raise XoscError(f"{where}: Range needs lowerLimit < upperLimit; got [{lo:g}, {hi:g}]")
    return lo, hi


class _Discrete:
    """A finite or Poisson distribution over values: ``values``, ``log_p`` (or a Poisson
    mean, truncated to its range)."""

    def __init__(self, values, weights=None, poisson=None, lo=None, hi=None, where=""):
        self.poisson, self.lo, self.hi = poisson, lo, hi
        if poisson is not None:
            from scipy import stats

            a = 0 if lo is None else max(0, math.ceil(lo))
            b = stats.poisson.ppf(1 - 1e-16, poisson) if hi is None else math.floor(hi)
            values = np.arange(a, int(b) + 1, dtype=np.float64)
            weights = stats.poisson.pmf(values, poisson)
            if weights.sum() <= 0:
                raise XoscError(f"{where}: PoissonDistribution has no mass in its Range")
        w = np.asarray(weights, np.float64)
        if (w < 0).any() or w.sum() <= 0:
            raise XoscError(f"{where}: weights must be >= 0 with a positive sum")
        self.values = np.asarray(values)
        self.log_p = np.log(w / w.sum())

    def sample(self, rng, n):
        return self.values[rng.choice(len(self.values), n, p=np.exp(self.log_p))]

    def log_pdf(self, x):
        x = np.asarray(x)
        out = np.full(x.shape, -np.inf)
        for v, lp in zip(self.values, self.log_p, strict=True):
            out = np.where(x == v, lp, out)
        return out


class _Histogram:
    """Piecewise-constant density: bin ``i`` has mass ``w_i / sum w`` over its range."""

    def __init__(self, bins, where=""):
        self.lo = np.array([b[0] for b in bins])
        self.hi = np.array([b[1] for b in bins])
        w = np.array([b[2] for b in bins], np.float64)
        if (w < 0).any() or w.sum() <= 0:
            raise XoscError(f"{where}: Histogram weights must be >= 0 with a positive sum")
        order = np.argsort(self.lo)
        if (self.lo[order][1:] < self.hi[order][:-1]).any():
            raise XoscError(f"{where}: Histogram bins overlap")
        self.p = w / w.sum()

    def sample(self, rng, n):
        i = rng.choice(len(self.p), n, p=self.p)
        return self.lo[i] + rng.uniform(size=n) * (self.hi[i] - self.lo[i])

    def log_pdf(self, x):
        x = np.asarray(x, np.float64)
        out = np.full(x.shape, -np.inf)
        with np.errstate(divide="ignore"):
            dens = np.log(self.p) - np.log(self.hi - self.lo)
        for lo, hi, d in zip(self.lo, self.hi, dens, strict=True):
            out = np.where((x >= lo) & (x < hi), d, out)
        return out


def _continuous(el: ET.Element, where: str) -> dict:
    """A jaxcutin.distributions column for Normal, Uniform, LogNormal (their ``Range``
    truncates: the ``low``/``high`` of the JSON format)."""
    lo, hi = _range_of(el, where, required=el.tag == "UniformDistribution")
    bounds = {k: v for k, v in (("low", lo), ("high", hi)) if v is not None}
    if el.tag == "UniformDistribution":
        return {"dist": "uniform", "low": lo, "high": hi}
    mean = _number(el.get("expectedValue"), f"{where} expectedValue")
    var = _number(el.get("variance"), f"{where} variance")
    if var <= 0:
        raise XoscError(f"{where}: variance must be > 0; got {var:g}")
    if el.tag == "NormalDistribution":
        return {"dist": "normal", "mean": mean, "sd": math.sqrt(var), **bounds}
    # LogNormalDistribution: expectedValue and variance of the variable itself (not of
    # its logarithm): sigma^2 = ln(1 + var / mean^2), mu = ln(mean) - sigma^2 / 2
    if mean <= 0:
        raise XoscError(f"{where}: a LogNormalDistribution's expectedValue must be > 0")
    s2 = math.log1p(var / mean**2)
    return {"dist": "lognormal", "mu": math.log(mean) - s2 / 2, "sigma": math.sqrt(s2),
            **bounds}


class _Column:
    """One continuous family (a column of the JSON format, ``spec``): truncated normal,
    uniform, truncated lognormal, with scipy's densities (independent of
    :mod:`jaxcutin.distributions`, which the tests compare them with)."""

    def __init__(self, spec: dict, where: str):
        from scipy import stats

        self.spec = spec
        fam = spec["dist"]
        lo, hi = spec.get("low", -np.inf), spec.get("high", np.inf)
        if fam == "uniform":
            self.dist, self.log = stats.uniform(lo, hi - lo), False
        elif fam == "normal":
            m, sd = spec["mean"], spec["sd"]
            self.dist, self.log = stats.truncnorm((lo - m) / sd, (hi - m) / sd, m, sd), False
        else:
            if lo < 0:
                raise XoscError(f"{where}: a LogNormalDistribution's Range must be >= 0")
            mu, sg = spec["mu"], spec["sigma"]
            llo = np.log(lo) if lo > 0 else -np.inf
            self.dist = stats.truncnorm((llo - mu) / sg, (np.log(hi) - mu) / sg, mu, sg)
            self.log = True

    def sample(self, rng, n):
        x = self.dist.ppf(rng.uniform(size=n))
        return np.exp(x) if self.log else x

    def log_pdf(self, x):
        x = np.asarray(x, np.float64)
        if not self.log:
            return self.dist.logpdf(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            lx = np.log(x)
            return np.where(x > 0, self.dist.logpdf(lx) - lx, -np.inf)


@dataclass
class Stochastic:
    """A Stochastic variation: ``numberOfTestRuns`` draws (``randomSeed``) of independent
    parameters; the rest at the template's values. ``json``: the same distribution in
    :mod:`jaxcutin.distributions`' format where every family has one there (Normal,
    Uniform, LogNormal)."""

    path: Path
    template: Path
    declarations: dict[str, Declaration]
    runs: int
    seed: int
    families: dict

    def sample(self, rng=None, n: int | None = None) -> pd.DataFrame:
        rng = np.random.default_rng(self.seed) if rng is None else rng
        n = self.runs if n is None else n
        frame = pd.DataFrame({k: f.sample(rng, n) for k, f in self.families.items()})
        for name, d in self.declarations.items():
            if name not in frame.columns:
                frame[name] = _value(d.value, d, name)
        return frame[list(self.declarations)]

    def log_pdf(self, cases: pd.DataFrame) -> np.ndarray:
        """The joint log-density (log-mass for the discrete ones) of the varied parameters."""
        return sum(f.log_pdf(cases[k].to_numpy()) for k, f in self.families.items())

    def json(self) -> dict | None:
        """The distribution in :mod:`jaxcutin.distributions`' format (the template's other
        parameters as ``value`` columns); None if a family has no counterpart there
        (Poisson, Histogram, ProbabilityDistributionSet)."""
        cols = {}
        for k, f in self.families.items():
            if not isinstance(f, _Column):
                return None
            cols[k] = f.spec
        for name, d in self.declarations.items():
            if name not in cols:
                cols[name] = {"dist": "value", "value": _value(d.value, d, name)}
        return {"scenario": "cut_in", "columns": cols}


def load_distribution(path):
    """A traffic distribution (:class:`jaxcutin.distributions.Distribution`) from a JSON
    file, or from a Stochastic variation file over a JRC-FSM cut-in template (its
    parameters ``ego_kmh``, ``cut_in_kmh`` or ``delta_v_kmh``, ``long_dist``,
    ``lat_vel``; such as ``jaxcutin export --scenario cut_in`` writes): ``rare`` and
    ``falsify``'s ``--distribution``."""
    from . import distributions

    if not str(path).lower().endswith(".xosc"):
        return distributions.load(path)
    st = load_stochastic(path, "file")
    doc = st.json()
    if doc is None:
        raise XoscError(f"{Path(path).name}: Poisson, Histogram and ProbabilityDistributionSet "
                        "have no counterpart in a traffic distribution (continuous columns)")
    try:
        return distributions.from_dict(doc, base_dir=Path(path).parent)
    except ValueError as e:
        raise XoscError(f"{Path(path).name}: {e}") from None


def load_stochastic(path, flag: str = "--cases") -> Stochastic:
    """Read a Stochastic variation file (see :class:`Stochastic`); ``flag`` names it in
    errors."""
    path, pvd, template, _, decls = _open_variation(path, flag)
    where = f"{flag} {path.name}"
    st = pvd.find("Stochastic")
    if st is None:
        raise XoscError(f"{where} has no Stochastic distribution")
    runs = _number(st.get("numberOfTestRuns"), f"{where} numberOfTestRuns")
    if runs < 1 or runs != int(runs):
        raise XoscError(f"{where}: numberOfTestRuns must be a positive integer; got {runs:g}")
    seed = st.get("randomSeed")
    seed = 0 if seed is None else int(_number(seed, f"{where} randomSeed"))
    families = {}
    for el in st.findall("StochasticDistribution"):
        name = el.get("parameterName", "")
        w = f"{where}: {name}"
        if name not in decls:
            raise XoscError(f"{w}: parameter not declared in the template {template.name}")
        if name in families:
            raise XoscError(f"{w}: varied twice")
        kids = [k for k in el if isinstance(k.tag, str)]
        if len(kids) != 1 or kids[0].tag not in STOCHASTIC:
            tag = kids[0].tag if kids else "nothing"
            raise XoscError(f"{w}: unsupported distribution element <{tag}> (supported: "
                            f"{', '.join(STOCHASTIC)})")
        k = kids[0]
        if k.tag in ("NormalDistribution", "UniformDistribution", "LogNormalDistribution"):
            families[name] = _Column(_continuous(k, w), w)
        elif k.tag == "PoissonDistribution":
            lo, hi = _range_of(k, w)
            families[name] = _Discrete(None, poisson=_number(k.get("expectedValue"),
                                                             f"{w} expectedValue"),
                                       lo=lo, hi=hi, where=w)
        elif k.tag == "Histogram":
            bins = []
            for b in k.findall("HistogramBin"):
                lo, hi = _range_of(b, w, required=True)
                bins.append((lo, hi, _number(b.get("weight"), f"{w} weight")))
            if not bins:
                raise XoscError(f"{w}: Histogram has no HistogramBin")
            families[name] = _Histogram(bins, w)
        else:  # ProbabilityDistributionSet
            els = k.findall("Element")
            if not els:
                raise XoscError(f"{w}: ProbabilityDistributionSet has no Element")
            vals = [_value(e.get("value", ""), decls[name], w) for e in els]
            families[name] = _Discrete(vals, [_number(e.get("weight"), f"{w} weight")
                                              for e in els], where=w)
    if not families:
        raise XoscError(f"{where}: Stochastic has no StochasticDistribution")
    return Stochastic(path, template, decls, int(runs), seed, families)
