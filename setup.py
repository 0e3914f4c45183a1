"""The C kernel's build (everything else is in pyproject.toml): cffi compiles csrc/ into the
extension ``_visplan_kernel`` with the machine's C compiler."""

from setuptools import setup

setup(cffi_modules=["csrc/build_ffi.py:ffibuilder"])
