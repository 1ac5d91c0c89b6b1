"""The one compiled module, optional: the Pose frame codec (protocol/_posecodec.c).

Where it does not build (no C compiler, ``CC=false pip install .``), the install goes on
without it and `protocol.codec` uses its Python reference path for every message.
"""

import numpy
from setuptools import Extension, setup

setup(ext_modules=[Extension("protocol._posecodec", ["protocol/_posecodec.c"],
                             include_dirs=[numpy.get_include()],
                             extra_compile_args=["-O2", "-Wall", "-Wextra"],
                             optional=True)])
