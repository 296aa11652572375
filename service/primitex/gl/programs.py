"""Shader loading: GLSL sources from the `shaders/` folder (shipped as primitex.shaders), one cache."""

from __future__ import annotations

import re
from functools import cache
from importlib import resources

import moderngl

_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.MULTILINE)


class ShaderError(RuntimeError):
    """A shader that is missing or does not compile; the message names the file."""


@cache
def shader_source(name: str) -> str:
    """The text of shaders/<name> with `#include "file"` lines expanded (one level is all we use)."""
    try:
        text = resources.files("primitex.shaders").joinpath(name).read_text()
    except FileNotFoundError:
        raise ShaderError(f"shader {name!r} not found in primitex.shaders") from None

    def expand(m: re.Match[str]) -> str:
        return shader_source(m.group(1))

    return _INCLUDE.sub(expand, text)


_programs: dict[tuple[int, tuple[str, ...]], moderngl.Program | moderngl.ComputeShader] = {}


def program(ctx: moderngl.Context, vertex: str, fragment: str | None = None) -> moderngl.Program:
    """A linked program from shader files, cached per context."""
    key = (id(ctx), (vertex, fragment or ""))
    if key not in _programs:
        try:
            _programs[key] = ctx.program(
                vertex_shader=shader_source(vertex),
                fragment_shader=shader_source(fragment) if fragment else None,
            )
        except moderngl.Error as e:
            raise ShaderError(f"{vertex} + {fragment}: {e}") from None
    return _programs[key]  # type: ignore[return-value]


def compute(ctx: moderngl.Context, name: str) -> moderngl.ComputeShader:
    """A compute shader from a .comp file, cached per context."""
    key = (id(ctx), (name,))
    if key not in _programs:
        try:
            _programs[key] = ctx.compute_shader(shader_source(name))
        except moderngl.Error as e:
            raise ShaderError(f"{name}: {e}") from None
    return _programs[key]  # type: ignore[return-value]



def uniforms_hold(prog: moderngl.Program | moderngl.ComputeShader, group: str, key: object) -> bool:
    """Whether `prog`'s uniforms of `group` are still those a caller wrote under `key` (programs are shared per
    context, so the key must name its owner too): callers skip rewriting uniforms that have not changed."""
    return prog.extra is not None and prog.extra.get(group) == key


def mark_uniforms(prog: moderngl.Program | moderngl.ComputeShader, group: str, key: object) -> None:
    """Record that `prog`'s uniforms of `group` now hold what `key` names (after writing them)."""
    if prog.extra is None:
        prog.extra = {}
    prog.extra[group] = key
