import os

# MuJoCo picks its OpenGL backend when first imported: headless EGL (mesa on a CPU) for the
# rendering tests, whichever test file imports mujoco first.
os.environ.setdefault("MUJOCO_GL", "egl")
