# The low-cost protocol of Wang et al. 2011 (notes sec. 3.5, Fig. 20) on a virtual gray
# interlock: three 400 mm samples cut at bias 0, 45 and 90 deg, each loaded with 7 bottom x 5
# side weights (35 tests, one bundle of 35 frames per sample), and three drape (bending) tests
# of a 200 x 50 mm strip over a table edge. One camera: 2D markers in the sample's plane.
#   snakemake -c2 --configfile config/examples/wang-gray-interlock.yaml \
#       results/wang-gray-interlock/measured/biaxial_45
# SI units (m, N, s, kg). See docs/cloth.md "The Wang et al. 2011 protocol".
seed: 2012
models: [wang, stvk]    # both families on the same tests (docs/cloth.md, Cross-model)

wang_experiments:
  biaxial_0:  {type: biaxial, bias_deg: 0, role: fit}
  biaxial_45: {type: biaxial, bias_deg: 45, role: fit}
  biaxial_90: {type: biaxial, bias_deg: 90, role: fit}
  drape_0:    {type: drape, bias_deg: 0, role: fit}
  drape_45:   {type: drape, bias_deg: 45, role: fit}
  drape_90:   {type: drape, bias_deg: 90, role: fit}
  # a held-out sample the paper did not cut (any bias angle works):
  # biaxial_22: {type: biaxial, bias_deg: 22.5, role: validation}

specimens:
  wang-gray-interlock:
    kind: cloth
    protocol: wang2011          # experiments from wang_experiments
    world:
      truth: gray-interlock     # ARCSim's secant reading; or {table: gray-interlock, form: energy}
      seed: 21
      noise: {position_m: 4.0e-4, force_rel: 0.01, force_offset_N: 0.005}
      wang2011:
        divisions: 64           # world mesh: 65 x 65 vertices on 400 mm (a fitter uses ~32 x 32)
        drape_divisions: 40
        # bottom_g: [0, 100, 200, 300, 400, 500, 600]   # defaults (grams)
        # side_g: [0, 100, 200, 300, 400]
