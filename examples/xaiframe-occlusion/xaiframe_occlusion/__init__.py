"""Example xaiframe plugin: occlusion (leave-one-feature-out) attributions."""
