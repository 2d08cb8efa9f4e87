"""Developer tools that check the package itself (``python -m sharpsplat.tools.layers``)."""
