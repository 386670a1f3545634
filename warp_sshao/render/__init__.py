"""The pipeline, one pass per module, each on plain arrays:

    raster (rasterize -> VisBuffer -> resolve_gbuffer -> GBuffer) -> occlusion/ (METHODS[name])
    -> filtering (4x4 blur, SH low-pass) -> shading -> pipeline.render (composes them, times them)
"""
