"""Build the codec's optional compiled fast path (protocol/_fastcodec.c); everything else is in pyproject.toml.

``optional=True``: where no C compiler or Python headers are found the install goes on, and protocol.codec
runs its pure-Python path (the same checks and results, slower).
"""

import numpy
from setuptools import Extension, setup

setup(ext_modules=[Extension("protocol._fastcodec", ["protocol/_fastcodec.c"], include_dirs=[numpy.get_include()],
                             optional=True,
                             extra_compile_args=["-O3", "-Wall", "-Wextra", "-Wno-missing-field-initializers"])])
