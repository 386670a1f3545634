"""Every kernel module hashes without code generation, so that a process loads the cached build at
once: a ``wp.static`` that reads a loop variable makes Warp generate the whole module's code just to
hash it, in every process (the 16-lane blur module's six kernels cost ~170 ms on each render)."""
import importlib

import pytest
import warp as wp

MODULES = ["warp_sshao.render.raster", "warp_sshao.render.raster.lanes16", "warp_sshao.render.filtering",
           "warp_sshao.render.filtering.lanes16", "warp_sshao.render.shading", "warp_sshao.study.probes",
           "warp_sshao.study.peers", "warp_sshao.render.occlusion.raytraced", "warp_sshao.render.temporal.lanes16",
           "warp_sshao.study.temporal", "warp_sshao.render.indirect", "warp_sshao.render.indirect.lanes16",
           *[f"warp_sshao.render.occlusion.{m}.lanes{n}" for m in ("ssao", "sshao", "ssdo") for n in (1, 16)]]


@pytest.mark.parametrize("name", MODULES)
def test_kernel_module_hashes_without_codegen(name):
    base, sep, lanes = name.rpartition(".lanes")
    module = importlib.import_module(base if sep else name)
    if name == "warp_sshao.render.raster.lanes16":  # lane kernels made on first use
        module.resolve_lanes_kernel(16)
    elif lanes and hasattr(module, "samplers"):
        module.samplers(int(lanes))
    elif sep and hasattr(module, "gatherers"):  # the bounce's gather kernels
        module.gatherers(int(lanes))
    elif sep and hasattr(module, "blur_lanes_kernels"):
        module.blur_lanes_kernels(int(lanes))
    elif sep and hasattr(module, "blend_kernels"):
        module.blend_kernels(int(lanes))
    kernels = list(wp.get_module(name).kernels.values())
    assert kernels, f"{name} has no kernels"
    deferred = [k.key for k in kernels if k.adj.has_unresolved_static_expressions]
    assert not deferred, f"{name}: wp.static reading a loop variable in {deferred}"
