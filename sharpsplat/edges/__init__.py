"""The paper, part 1: building masks and the edge maps E_SAM, precomputed and cached
(docs/edges.md).

Modules (imported directly; this package imports nothing, so `sharpsplat --help` stays light):
    maps       image_edges (renders, differentiable), building_edges (targets)
    masks      MaskSource and the folder / scene / none sources
    sam3       Sam3Masks: SAM 3 text-prompted masks through transformers' Sam3Model
    clipseg    ClipSegMasks: a lighter, ungated, coarser text-prompted source
    hub        model folders: local or from the Hugging Face Hub, checked, identified
    sources    make_mask_source: a source by name, with config.MaskConfig's settings
    io         mask and 16-bit edge-map files, hashes
    cache      build_cache, EdgeCache (open, names, params, load, load_mask, check)
    preview    overlays and the contact sheet
    cli_edges  the `sharpsplat edges` verb
The edge maps' parameters (EdgeParams) are in sharpsplat/config.py with every other default.
"""
