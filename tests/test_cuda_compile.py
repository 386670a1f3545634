"""Every kernel module that runs on CUDA compiles for it (PTX for sm_90 through NVRTC), so the kernels
tested on the CPU here are also valid CUDA, even on a machine without a GPU. The sample-loop kernels
run on CUDA in their one-lane build (parallel.pixel_lanes), the module "<name>.lanes1"."""
import importlib

import pytest
import warp as wp

KERNEL_MODULES = ["warp_sshao.render.raster", "warp_sshao.render.filtering", "warp_sshao.render.shading",
                  "warp_sshao.study.peers",
                  "warp_sshao.render.occlusion.ssao.lanes1", "warp_sshao.render.occlusion.sshao.lanes1",
                  "warp_sshao.render.occlusion.ssdo.lanes1", "warp_sshao.render.occlusion.raytraced",
                  "warp_sshao.render.indirect", "warp_sshao.render.indirect.lanes1",
                  "warp_sshao.render.temporal.lanes1"]


def _nvrtc_available() -> bool:
    wp.init()
    runtime = wp._src.context.runtime
    return getattr(runtime, "toolkit_version", None) is not None


@pytest.mark.skipif(not _nvrtc_available(), reason="this Warp build has no NVRTC to compile CUDA with")
@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_kernel_module_compiles_for_cuda(name, tmp_path):
    module = importlib.import_module(name.removesuffix(".lanes1"))
    if name.endswith(".lanes1"):  # the one-lane kernels are made on first use
        getattr(module, "samplers", None) and module.samplers(1)
        getattr(module, "gatherers", None) and module.gatherers(1)
        getattr(module, "blend_kernels", None) and module.blend_kernels(1)
    out = wp.compile_aot_module(name, arch=90, module_dir=tmp_path, use_ptx=True)
    assert out and all(p.exists() and p.stat().st_size > 0 for p in out)
    assert all(p.suffix == ".ptx" for p in out)


# the slice-walk variants, one module each (``horizon.variant_tag``): GTAO with the bent normal, and
# SSSHO's horizon and bitmask kernels with shV and fused
HORIZON_VARIANTS = [(False, 1, 2, False, True), (False, 3, 3, False, False), (True, 3, 0, True, False)]


@pytest.mark.skipif(not _nvrtc_available(), reason="this Warp build has no NVRTC to compile CUDA with")
@pytest.mark.parametrize("variant", HORIZON_VARIANTS)
def test_horizon_kernels_compile_for_cuda(variant, tmp_path):
    from warp_sshao.render.occlusion import horizon
    kernel = horizon.sampler(1, *variant)
    out = wp.compile_aot_module(kernel.module.name, arch=90, module_dir=tmp_path, use_ptx=True)
    assert kernel.module.name.endswith(".lanes1")
    assert out and all(p.exists() and p.stat().st_size > 0 and p.suffix == ".ptx" for p in out)


# the slice walk that records its marked steps for the bounce (``Frame.record_steps``; the point
# kernels' recording variants differ from theirs by one store per chunk of 32 samples)
@pytest.mark.skipif(not _nvrtc_available(), reason="this Warp build has no NVRTC to compile CUDA with")
def test_recording_kernel_compiles_for_cuda(tmp_path):
    from warp_sshao.render.occlusion import horizon
    kernel = horizon.sampler(1, True, 3, 0, True, False, False, True)
    assert kernel.module.name.endswith("_rec.lanes1")
    out = wp.compile_aot_module(kernel.module.name, arch=90, module_dir=tmp_path, use_ptx=True)
    assert out and all(p.exists() and p.stat().st_size > 0 and p.suffix == ".ptx" for p in out)
