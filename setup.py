"""The optional compiled inner loop of the fit (src/spherecal/fit/_kernels.c).

Everything else is in pyproject.toml. The extension is optional: where no C compiler is found the
package installs without it and the fit runs its numpy path (same results, several times slower;
``spherecal.fit.geometric.KERNELS`` says which is in use).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("spherecal.fit._kernels", ["src/spherecal/fit/_kernels.c"], optional=True,
                             extra_compile_args=["-O3", "-fno-math-errno", "-std=c99", "-Wall", "-Wextra"])])
