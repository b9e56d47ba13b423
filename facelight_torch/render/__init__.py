"""Render: precomputed radiance transfer of virtual objects, the bundled assets, the compositor that draws them over the frame."""
