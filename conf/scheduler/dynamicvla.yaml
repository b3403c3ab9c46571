# DynamicVLA-style baseline: continuous inference (g = 0), elapsed actions dropped (buffer = new[d:]).
name: dynamicvla
gap_steps: 0
