"""Building masks and the paper's edge maps, precomputed and cached (docs/edges.md).

Modules (imported directly; this package imports nothing, so `sharpsplat --help` stays light):
    maps     image_edges (renders, differentiable), building_edges (targets), EdgeParams
    masks    MaskSource and the folder / scene / none sources, make_mask_source
    sam3     Sam3Masks: SAM 3 text-prompted masks through transformers' Sam3Model
    cache    build_cache, EdgeCache (open, names, params, load, load_mask, check)
    preview  overlays and the contact sheet
"""
