"""Print the NPY_DISABLE_CPU_FEATURES value that narrows numpy's SIMD dispatch to its baseline.

CI runs the float-sensitive tests a second time with it, so that a summation order other than
this CPU's best kernels shows an exact float comparison before it lands. Only dispatch targets
this CPU has are named (numpy refuses to disable what it never enabled), and nothing is forced:
the baseline runs on every x86-64 CPU numpy supports.
"""

from numpy._core import _multiarray_umath as umath

found = [name for name in umath.__cpu_dispatch__ if umath.__cpu_features__.get(name)]
print(" ".join(found))
