"""The optional compiled inner loop of the fit (src/spherecal/fit/_kernels.c).

Everything else is in pyproject.toml. The extension is optional: where no C compiler is found the
package installs without it and the fit runs its numpy path (same results to rounding, about twice
as slow; ``spherecal.fit.geometric.KERNELS`` and ``spherecal --profile`` say which is in use).
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

# no fused multiply-add (-ffp-contract=off: clang contracts by default, GCC does under -march=native),
# so every build of the kernels gives the same values; errno-free sqrt so that its loops vectorise
GCC_LIKE = ["-O3", "-std=c99", "-fno-math-errno", "-ffp-contract=off", "-Wall", "-Wextra"]
MSVC = ["/O2", "/fp:precise"]


class BuildExt(build_ext):
    def build_extensions(self):
        flags = MSVC if self.compiler.compiler_type == "msvc" else GCC_LIKE
        for ext in self.extensions:
            ext.extra_compile_args = flags
        super().build_extensions()


setup(ext_modules=[Extension("spherecal.fit._kernels", ["src/spherecal/fit/_kernels.c"], optional=True)],
      cmdclass={"build_ext": BuildExt})
