# Primitex shaders (GLSL), loaded by primitex.gl.programs
