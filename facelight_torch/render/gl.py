"""The OpenGL entry points the compositor and its shadow layer use, from PyOpenGL's raw bindings.

``from OpenGL import GL`` builds PyOpenGL's whole API: every GL version 1.0-4.6 with its wrapper functions (250
modules; 9.4 MB of resident memory and about 0.1 s here, 0.6 s under load), of which the video loop calls 50
functions. This module imports only the raw version modules those functions are in (``OpenGL.raw.GL.VERSION``
1.0-3.0: 2.9 MB; the same ctypes functions ``OpenGL.GL`` re-exports, with the same ``glGetError`` check after
each call) and gives the few whose PyOpenGL wrapper converts arguments or results the wrapper's call form:
``glGen*(n)`` return the name (n = 1) or an array of names, ``glGet*iv(object, pname)`` an int,
``glGet*InfoLog(object)`` bytes, ``glShaderSource(shader, source)`` takes a str, ``glGetUniformLocation(program,
name)`` a str, ``glBufferData(target, size, array, usage)`` and ``glReadPixels(..., array=buffer)`` a contiguous
numpy array, ``glDelete*(n, names)`` a uint32 array. Call sites read as with PyOpenGL
(``from facelight_torch.render import gl as GL``; ``GL.glEnable(GL.GL_DEPTH_TEST)``); the GL commands and so the
pictures are the same (``tests/test_compositor.py``). The EGL context itself is made with ``OpenGL.EGL``
(:class:`facelight_torch.render.prt_gl.EGLContext`), which must have installed the EGL platform first.

Example:
    >>> from facelight_torch.render.prt_gl import EGLContext
    >>> ctx = EGLContext()
    >>> from facelight_torch.render import gl as GL
    >>> prog = GL.glCreateProgram(); GL.glGetProgramiv(prog, GL.GL_LINK_STATUS)
    0
    >>> GL.glDeleteProgram(prog); ctx.release()
"""
from __future__ import annotations

import ctypes
import os

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless, as prt_gl.EGLContext (before OpenGL is imported)
from OpenGL.raw.GL.VERSION import GL_1_0, GL_1_1, GL_1_3, GL_1_4, GL_1_5, GL_2_0, GL_3_0

from OpenGL.raw.GL.VERSION.GL_1_0 import (  # noqa: F401 - re-exported as this module's API
    glClear, glClearColor, glColorMask, glCullFace, glDepthFunc, glDepthMask, glDisable, glEnable, glFlush, glScissor,
    glViewport)
from OpenGL.raw.GL.VERSION.GL_1_1 import (  # noqa: F401
    GL_BACK, GL_BLEND, GL_COLOR_BUFFER_BIT, GL_CULL_FACE, GL_DEPTH_BUFFER_BIT, GL_DEPTH_TEST, GL_FALSE, GL_FLOAT,
    GL_LEQUAL, GL_LESS, GL_NEAREST, GL_RGBA, GL_RGBA8, GL_SCISSOR_TEST, GL_TRIANGLES, GL_TRUE, GL_UNSIGNED_BYTE,
    GL_UNSIGNED_INT, glDrawElements)
from OpenGL.raw.GL.VERSION.GL_1_3 import GL_MULTISAMPLE  # noqa: F401
from OpenGL.raw.GL.VERSION.GL_1_4 import GL_DEPTH_COMPONENT24, glMultiDrawElements  # noqa: F401
from OpenGL.raw.GL.VERSION.GL_1_5 import (  # noqa: F401
    GL_ARRAY_BUFFER, GL_ELEMENT_ARRAY_BUFFER, GL_STATIC_DRAW, glBindBuffer)
from OpenGL.raw.GL.VERSION.GL_2_0 import (  # noqa: F401
    GL_COMPILE_STATUS, GL_FRAGMENT_SHADER, GL_INFO_LOG_LENGTH, GL_LINK_STATUS, GL_VERTEX_SHADER, glAttachShader,
    glCompileShader, glCreateProgram, glCreateShader, glDeleteProgram, glDeleteShader, glEnableVertexAttribArray,
    glGetUniformfv, glLinkProgram, glUniform1f, glUniform3f, glUseProgram, glVertexAttribPointer)
from OpenGL.raw.GL.VERSION.GL_3_0 import (  # noqa: F401
    GL_COLOR_ATTACHMENT0, GL_DEPTH_ATTACHMENT, GL_DRAW_FRAMEBUFFER, GL_FRAMEBUFFER, GL_FRAMEBUFFER_COMPLETE,
    GL_READ_FRAMEBUFFER, GL_RENDERBUFFER, glBindFramebuffer, glBindRenderbuffer, glBindVertexArray,
    glBlitFramebuffer, glCheckFramebufferStatus, glFramebufferRenderbuffer, glRenderbufferStorage,
    glRenderbufferStorageMultisample)

del GL_1_1, GL_1_3, GL_1_4


def _names(raw, n: int):
    out = np.zeros(int(n), np.uint32)
    raw(int(n), out)
    return int(out[0]) if n == 1 else out


def glGenBuffers(n: int):
    """``n`` new buffer names: an int for n = 1, else a (n,) uint32 array (PyOpenGL's form)."""
    return _names(GL_1_5.glGenBuffers, n)


def glGenFramebuffers(n: int):
    """``n`` new framebuffer names (as :func:`glGenBuffers`)."""
    return _names(GL_3_0.glGenFramebuffers, n)


def glGenRenderbuffers(n: int):
    """``n`` new renderbuffer names (as :func:`glGenBuffers`)."""
    return _names(GL_3_0.glGenRenderbuffers, n)


def glGenVertexArrays(n: int):
    """``n`` new vertex array names (as :func:`glGenBuffers`)."""
    return _names(GL_3_0.glGenVertexArrays, n)


def _delete(raw, n: int, names) -> None:
    raw(int(n), np.ascontiguousarray(names, np.uint32))


def glDeleteBuffers(n: int, names) -> None:
    """Delete ``n`` buffers, ``names`` (n,) uint32."""
    _delete(GL_1_5.glDeleteBuffers, n, names)


def glDeleteFramebuffers(n: int, names) -> None:
    """Delete ``n`` framebuffers, ``names`` (n,) uint32."""
    _delete(GL_3_0.glDeleteFramebuffers, n, names)


def glDeleteRenderbuffers(n: int, names) -> None:
    """Delete ``n`` renderbuffers, ``names`` (n,) uint32."""
    _delete(GL_3_0.glDeleteRenderbuffers, n, names)


def glDeleteVertexArrays(n: int, names) -> None:
    """Delete ``n`` vertex arrays, ``names`` (n,) uint32."""
    _delete(GL_3_0.glDeleteVertexArrays, n, names)


def _contiguous(a: np.ndarray, what: str) -> np.ndarray:
    if not (isinstance(a, np.ndarray) and a.flags.c_contiguous):
        raise TypeError(f"{what} needs a C-contiguous numpy array, got {type(a).__name__}")
    return a


def glBufferData(target: int, size: int, data: np.ndarray, usage: int) -> None:
    """Upload ``size`` bytes of the C-contiguous array ``data`` (any shape) to the buffer bound at ``target``."""
    GL_1_5.glBufferData(target, int(size), _contiguous(data, "glBufferData"), usage)


def glReadPixels(x: int, y: int, width: int, height: int, format: int, type: int, array: np.ndarray) -> np.ndarray:
    """Read the box into ``array`` (C-contiguous, any shape, at least width x height pixels of ``format``;
    PyOpenGL's ``array=`` form); returns it."""
    GL_1_0.glReadPixels(x, y, width, height, format, type, _contiguous(array, "glReadPixels"))
    return array


def glShaderSource(shader: int, source: str) -> None:
    """Set the shader's source text (one string)."""
    text = ctypes.c_char_p(source.encode())
    GL_2_0.glShaderSource(shader, 1, ctypes.cast(ctypes.pointer(text), ctypes.POINTER(ctypes.POINTER(ctypes.c_char))),
                          None)


def _iv(raw, obj: int, pname: int) -> int:
    out = np.zeros(1, np.int32)
    raw(obj, pname, out)
    return int(out[0])


def glGetShaderiv(shader: int, pname: int) -> int:
    """A shader parameter (e.g. ``GL_COMPILE_STATUS``) as an int."""
    return _iv(GL_2_0.glGetShaderiv, shader, pname)


def glGetProgramiv(program: int, pname: int) -> int:
    """A program parameter (e.g. ``GL_LINK_STATUS``) as an int."""
    return _iv(GL_2_0.glGetProgramiv, program, pname)


def _log(raw, iv, obj: int) -> bytes:
    n = iv(obj, GL_INFO_LOG_LENGTH)
    if n <= 0:
        return b""
    buf = ctypes.create_string_buffer(n)
    raw(obj, n, None, buf)
    return buf.value


def glGetShaderInfoLog(shader: int) -> bytes:
    """The shader's info log (compiler messages)."""
    return _log(GL_2_0.glGetShaderInfoLog, glGetShaderiv, shader)


def glGetProgramInfoLog(program: int) -> bytes:
    """The program's info log (linker messages)."""
    return _log(GL_2_0.glGetProgramInfoLog, glGetProgramiv, program)


def glGetUniformLocation(program: int, name: str) -> int:
    """The location of the uniform ``name`` in ``program`` (-1 when it has none)."""
    return int(GL_2_0.glGetUniformLocation(program, name.encode()))


__all__ = sorted(n for n in dir() if n.startswith(("gl", "GL_")))
