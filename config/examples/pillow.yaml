# A virtual foam pillow poked by disc probes (Bickel et al. 2009; notes sec. 3.4 and ch. 4):
# 16 pokes x 3 depths = 48 example deformations, 4 pokes held out for validation.
#   snakemake -c2 --configfile config/examples/pillow.yaml results/pillow/measured/poke_01
#   snakemake -c2 --configfile config/examples/pillow.yaml results/pillow/tet.vtu
# SI units (m, N, s, kg). See docs/tissue.md.
seed: 2012
models: [stvk]          # placeholder until the tissue fitting models land (ddsim/tissue)

tissue_experiments:
  poke_01: {probe_diameter_m: 0.01, site_m: [-0.03, -0.03], depths_m: [0.002, 0.004, 0.006], role: fit}
  poke_02: {probe_diameter_m: 0.02, site_m: [0.0, -0.03], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_03: {probe_diameter_m: 0.03, site_m: [0.03, -0.03], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_04: {probe_diameter_m: 0.01, site_m: [-0.03, 0.0], depths_m: [0.002, 0.004, 0.006], role: fit}
  poke_05: {probe_diameter_m: 0.02, site_m: [0.0, 0.0], depths_m: [0.003, 0.006, 0.009], role: validation}
  poke_06: {probe_diameter_m: 0.03, site_m: [0.03, 0.0], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_07: {probe_diameter_m: 0.01, site_m: [-0.03, 0.03], depths_m: [0.002, 0.004, 0.006], role: fit}
  poke_08: {probe_diameter_m: 0.02, site_m: [0.0, 0.03], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_09: {probe_diameter_m: 0.03, site_m: [0.03, 0.03], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_10: {probe_diameter_m: 0.01, site_m: [-0.015, -0.015], depths_m: [0.002, 0.004, 0.006], role: validation}
  poke_11: {probe_diameter_m: 0.02, site_m: [0.015, 0.015], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_12: {probe_diameter_m: 0.03, site_m: [0.02, -0.012], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_13: {probe_diameter_m: 0.01, site_m: [-0.04, 0.015], depths_m: [0.002, 0.004, 0.006], role: validation}
  poke_14: {probe_diameter_m: 0.02, site_m: [0.04, -0.02], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_15: {probe_diameter_m: 0.03, site_m: [-0.012, 0.04], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_16: {probe_diameter_m: 0.01, site_m: [0.015, -0.04], depths_m: [0.002, 0.004, 0.006], role: validation}

specimens:
  pillow:
    kind: solid
    world:
      shape: pillow
      truth: foam_pillow       # or {preset: foam_pillow, youngs_modulus_Pa: 3.0e+4, inclusion: {stiffness_ratio: 6}}
      elements: 12000          # the world's own mesh, 6-7x finer than the fitter's (24000: ~3x slower)
      seed: 21
      plate: contact           # one-sided, the base does not slip; or sliding (frictionless), fixed (glued)
      markers: 40
      noise: {position_m: 3.0e-4, force_rel: 0.02, force_offset_N: 0.01, reading_counts: 2.0, miss_rate: 0.03, tilt_rad: 0.02}
      effects: []
    tetrahedralize: {elements: 1805}    # the fitting mesh (Bickel et al.: 1,805 elements)
