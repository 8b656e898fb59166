"""Click options shared by several ``mfm`` commands (same name, same meaning), and the
options ``--<stage>-<parameter>`` of every stage parameter, generated from the stage
table (:mod:`pipeline.stagetable`) and its parameter classes' docstrings."""
import dataclasses
import inspect
import re

import click
import yaml

from pipeline import stagetable
from pipeline.io import UNITS_TO_MM

#: ``--units mm|cm|m``: units of the scan file's coordinates.
units_option = click.option(
    "--units", type=click.Choice(list(UNITS_TO_MM)), default="mm", show_default=True,
    help="Units of the scan file's coordinates.")

#: ``--model STORE``: the store of a build that holds the model.
model_option = click.option(
    "--model", "store", required=True, help="Store of a build (`mfm build`) holding the model.")

#: ``--reference REF.npz``: a reference written by ``mfm calibrate`` or ``mfm reference``
#: (or ``builtin``).
reference_option = click.option(
    "--reference", "reference", default="builtin", show_default=True,
    help="The reference template: `builtin` (the shipped ICT face), a REF.npz written "
         "by `mfm calibrate` (the same mesh, landmarks where your annotators put them) or "
         "by `mfm reference` (your own template mesh and landmarks).")


def attribute_docs(cls):
    """{field: first sentence} from the numpydoc ``Attributes`` section of a dataclass."""
    doc = inspect.getdoc(cls) or ""
    out, name = {}, None
    for line in doc.splitlines():
        m = re.match(r"^(\w+) : ", line)
        if m:
            name = m.group(1)
            out[name] = ""
        elif name and line.startswith("    ") and line.strip():
            out[name] = (out[name] + " " + line.strip()).strip()
        elif not line.strip():
            name = None
    return {k: v.split(". ")[0].rstrip(".") for k, v in out.items() if v}


def field_default(f):
    """The default value of a dataclass field (None when it has none)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def stage_option_specs(table=None):
    """``(declaration, stage, field, default, help, click kwargs)`` for every parameter of
    every stage of the stage table (its parameter class's fields and docstring)."""
    specs = []
    for stage in (stagetable.STAGES if table is None else table):
        cls = stage.param_class()
        docs = attribute_docs(cls)
        for f in dataclasses.fields(cls):
            default = field_default(f)
            name = f"--{stage.name}-{f.name.replace('_', '-')}"
            what = docs.get(f.name, f.name)
            if isinstance(default, bool):
                kw, decl = {}, f"{name}/--{stage.name}-no-{f.name.replace('_', '-')}"
            elif isinstance(default, (tuple, list)):
                kw = dict(nargs=len(default), type=type(default[0]) if default else float)
                decl = name
            elif isinstance(default, (int, float, str)):
                kw, decl = dict(type=type(default)), name
            else:  # None or other types: a YAML value
                kw, decl = dict(type=str), name
                what += " (a YAML value)"
            specs.append((decl, stage.name, f.name, default, what, kw))
    return specs


def stage_options(with_defaults):
    """Decorator adding the options ``--<stage>-<parameter>``: with their defaults
    (``mfm register``), or unset unless given, to override the catalog (``mfm build``).
    The command receives them as ``stage_options`` (:func:`stage_overrides` reads it)."""
    def deco(fn):
        for decl, stage, fname, default, what, kw in reversed(stage_option_specs()):
            shown = f" [default: {default!r}]" if with_defaults else \
                f" (overrides the catalog; default {default!r})"
            kw = dict(kw, help=f"{stage}: {what}{shown}", show_default=False,
                      default=(tuple(default) if isinstance(default, (list, tuple)) else default)
                      if with_defaults and default is not None else None)
            fn = click.option(decl, f"stage__{stage}__{fname}", **kw)(fn)
        return fn
    return deco


def stage_overrides(options):
    """``{stage: {parameter: value}}`` of the options :func:`stage_options` added that
    are set (click's keyword arguments ``stage__<stage>__<field>``)."""
    yaml_fields = {(s, f) for decl, s, f, default, what, kw in stage_option_specs()
                   if default is None}
    out = {}
    for key, value in options.items():
        if not key.startswith("stage__") or value is None:
            continue
        _, stage, name = key.split("__", 2)
        if (stage, name) in yaml_fields:
            value = yaml.safe_load(value)
        out.setdefault(stage, {})[name] = list(value) if isinstance(value, tuple) else value
    return out
