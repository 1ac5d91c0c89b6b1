"""The one compiled module: the Pose frame codec (protocol/_posecodec.c), against numpy."""

import numpy
from setuptools import Extension, setup

setup(ext_modules=[Extension("protocol._posecodec", ["protocol/_posecodec.c"],
                             include_dirs=[numpy.get_include()],
                             extra_compile_args=["-O2", "-Wall", "-Wextra"])])
