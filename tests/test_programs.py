"""Shader loading: the host's constants written into the sources, includes from ctx.includes, one cache per context."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from importlib import resources

import pytest

from primitex.gl import gram, lm
from primitex.gl.programs import ShaderError, compute, include_names, program, shader_source

# every shader whose constants Python owns, with the defines its driver passes
OWNED = {"lm.comp": lm.LM_DEFINES, "gram.comp": gram.GRAM_DEFINES, "texstats.comp": gram.STATS_DEFINES,
         "sigmas.comp": gram.STATS_DEFINES}


@pytest.mark.parametrize("name", sorted(OWNED))
def test_loaded_source_carries_the_python_constants(name: str) -> None:
    defines = OWNED[name]
    raw = resources.files("primitex.shaders").joinpath(name).read_text()
    loaded = shader_source(name, defines)
    lines = loaded.splitlines()
    assert lines[0] == raw.splitlines()[0] == "#version 430"
    assert lines[1: 1 + len(defines)] == [f"#define {k} {v}u" for k, v in defines.items()], \
        "the defines come right after #version, each with the host's value"
    assert loaded.endswith(raw.split("\n", 1)[1])
    declared = set(re.findall(r"^\s*#define\s+(\w+)", raw, re.MULTILINE))
    assert not declared & set(defines), f"{name} declares a constant that Python owns: {declared & set(defines)}"


def test_lm_layout_matches_the_host() -> None:
    d = lm.LM_DEFINES
    assert d["S_COST"] == lm.S_COST and d["S_SKIPPED"] == lm.S_SKIPPED and d["S_X"] == lm.S_X
    assert d["S_H"] == lm.S_X + gram.MAX_PARAMS and d["S_UPPER"] + gram.MAX_PARAMS == d["S_BASE"] == lm.S_BASE
    assert d["S_JTJ"] == lm.S_BASE + lm.MAX_THETA and d["S_A"] + gram.MAX_PARAMS ** 2 == lm.N_STATE
    assert d["MAX_P"] == gram.MAX_PARAMS and d["N_ARGS"] == lm.N_ARGS
    used = set(re.findall(r"\bS_[A-Z0-9_]+\b", shader_source("lm.comp")))
    assert used <= set(d), f"lm.comp uses state offsets that gl/lm.py does not define: {used - set(d)}"


def test_shaders_compile_with_their_defines_and_are_cached(gl_ctx) -> None:
    for name, defines in OWNED.items():
        prog = compute(gl_ctx, name, defines)
        assert compute(gl_ctx, name, dict(defines)) is prog, "one program per file and defines"
    assert program(gl_ctx, "uvspace.vert", "uvspace.frag") is program(gl_ctx, "uvspace.vert", "uvspace.frag")
    assert set(include_names()) >= {"pose.glsl", "mesh_common.glsl", "visibility.glsl"}
    assert all(gl_ctx.includes[n] == shader_source(n) for n in include_names()), "includes come from ctx.includes"


def test_a_shader_without_its_defines_fails_naming_the_file(gl_ctx) -> None:
    with pytest.raises(ShaderError, match=r"^lm\.comp: "):
        compute(gl_ctx, "lm.comp")
    with pytest.raises(ShaderError, match="'nothing.comp' not found"):
        compute(gl_ctx, "nothing.comp")


def test_cache_lives_and_dies_with_its_context() -> None:
    """Each context gets its own programs, and a context that is gone takes them along (a module-level cache
    keyed by id(ctx) kept every context alive, or would hand a reused id the old context's programs)."""
    code = """
        import gc
        import weakref
        import moderngl
        from primitex.gl.programs import compute

        for _ in range(3):
            ctx = moderngl.create_context(standalone=True, backend="egl", require=430)
            prog = compute(ctx, "gram_sum.comp")
            assert prog.ctx is ctx and compute(ctx, "gram_sum.comp") is prog
            gone = weakref.ref(ctx)
            ctx.release()
            del ctx, prog
            gc.collect()
            assert gone() is None, "the cache kept a released context alive"
        print("ok")
    """
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
