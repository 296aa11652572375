"""Shader loading: GLSL sources from the `shaders/` folder (shipped as primitex.shaders), one cache per context.

Constants that the host and a shader must agree on are owned by Python: the module that drives a shader passes
them as `defines`, and they are written into the source after its `#version` line (as pyrender's
ShaderProgramCache does), so the .comp file never declares them itself. `#include "file.glsl"` lines are
resolved by moderngl from `ctx.includes`, which holds every .glsl file of the folder (one level of includes).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import cache
from importlib import resources
from typing import TypeVar

import moderngl

Defines = Mapping[str, int | str]  # an int is written as a GLSL uint ("66u"), a str as it stands
_CACHE = "primitex.programs"  # the key of this module's cache in ctx.extra
_P = TypeVar("_P", moderngl.Program, moderngl.ComputeShader)


class ShaderError(RuntimeError):
    """A shader that is missing or does not compile; the message names the file."""


@cache
def _file_text(name: str) -> str:
    try:
        return resources.files("primitex.shaders").joinpath(name).read_text()
    except FileNotFoundError:
        raise ShaderError(f"shader {name!r} not found in primitex.shaders") from None


def define_lines(defines: Defines) -> str:
    """`#define NAME VALUE` lines, one per entry, in the mapping's order."""
    return "".join(f"#define {k} {f'{v}u' if isinstance(v, int) else v}\n" for k, v in defines.items())


def shader_source(name: str, defines: Defines | None = None) -> str:
    """The text of shaders/<name> as it is compiled: `defines` placed right after its `#version` line."""
    text = _file_text(name)
    if not defines:
        return text
    head, sep, body = text.partition("\n")
    if not head.startswith("#version"):
        raise ShaderError(f"shader {name!r} must begin with its #version line to take defines")
    return head + sep + define_lines(defines) + body


def include_names() -> list[str]:
    """The .glsl files that shaders may `#include`."""
    return sorted(f.name for f in resources.files("primitex.shaders").iterdir() if f.name.endswith(".glsl"))


def _cache(ctx: moderngl.Context) -> dict[tuple[object, ...], moderngl.Program | moderngl.ComputeShader]:
    """This context's programs, kept on the context itself (an id(ctx) key could be reused by a later context);
    the first call also gives the context the include files."""
    if ctx.extra is None:
        ctx.extra = {}
    programs = ctx.extra.get(_CACHE)
    if programs is None:
        for inc in include_names():
            ctx.includes[inc] = _file_text(inc)
        programs = ctx.extra[_CACHE] = {}
    return programs


def _build(ctx: moderngl.Context, key: tuple[object, ...], what: str, make: Callable[[], _P]) -> _P:
    programs = _cache(ctx)
    if key not in programs:
        try:
            programs[key] = make()
        except (moderngl.Error, KeyError) as e:  # KeyError: moderngl's "cannot include" for an unknown file
            raise ShaderError(f"{what}: {e}") from None
    return programs[key]  # type: ignore[return-value]


def program(ctx: moderngl.Context, vertex: str, fragment: str | None = None) -> moderngl.Program:
    """A linked program from shader files, cached per context."""
    return _build(ctx, ("program", vertex, fragment or ""), f"{vertex} + {fragment}", lambda: ctx.program(
        vertex_shader=shader_source(vertex), fragment_shader=shader_source(fragment) if fragment else None))


def compute(ctx: moderngl.Context, name: str, defines: Defines | None = None) -> moderngl.ComputeShader:
    """A compute shader from a .comp file with the host's `defines`, cached per context and defines."""
    key = ("compute", name, tuple((defines or {}).items()))
    return _build(ctx, key, name, lambda: ctx.compute_shader(shader_source(name, defines)))


def uniforms_hold(prog: moderngl.Program | moderngl.ComputeShader, group: str, key: object) -> bool:
    """Whether `prog`'s uniforms of `group` are still those a caller wrote under `key` (programs are shared per
    context, so the key must name its owner too): callers skip rewriting uniforms that have not changed."""
    return prog.extra is not None and prog.extra.get(group) == key


def mark_uniforms(prog: moderngl.Program | moderngl.ComputeShader, group: str, key: object) -> None:
    """Record that `prog`'s uniforms of `group` now hold what `key` names (after writing them)."""
    if prog.extra is None:
        prog.extra = {}
    prog.extra[group] = key
