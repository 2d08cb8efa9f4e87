"""SharpSplat: 3D Gaussian Splatting of buildings with building-edge supervision."""

import importlib.abc
import importlib.util
import os
import sys

# libgomp's default spin-waiting made 2-thread renders ~3x slower on shared cores (measured in
# benchmarks/bench_rasterizer.py). It only takes effect before torch starts its OpenMP runtime,
# so it is set here, at the first import of the package. A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"


class _WarmAfterTorch(importlib.abc.MetaPathFinder):
    """Runs `sharpsplat.vml_warmup.warm_up` right after torch's own import, before any of our
    code (or a user's) can compute with it: MKL's first-call race (vml_warmup's docstring)
    then cannot happen, whichever module imports torch first. Removes itself on first use."""

    def find_spec(self, name, path=None, target=None):  # noqa: ANN001, ANN201 (importlib's)
        if name != "torch":
            return None
        sys.meta_path.remove(self)  # also keeps the search below from finding this hook
        spec = importlib.util.find_spec("torch")
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_warm(module) -> None:  # noqa: ANN001
            exec_module(module)
            from sharpsplat import vml_warmup

            vml_warmup.warm_up()

        spec.loader.exec_module = exec_then_warm  # type: ignore[method-assign]
        return spec


if "torch" in sys.modules:
    from sharpsplat import vml_warmup

    vml_warmup.warm_up()
else:
    sys.meta_path.insert(0, _WarmAfterTorch())
