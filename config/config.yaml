# ddsim embedded default configuration. Validated against config/schema.yaml.
# SI units throughout (m, N, s, kg).
seed: 2012
models: [spring, soft_constraints, stvk]

# The cloth experiments of Miguel et al. 2012 (notes sec. 3.5): five with
# near-isolated strain for fitting, two corner pulls for validation.
cloth_experiments:
  stretch_warp:  {type: stretch, direction: warp, role: fit}
  stretch_weft:  {type: stretch, direction: weft, role: fit}
  shear:         {type: shear, role: fit}
  bend_warp:     {type: bend, direction: warp, role: fit}
  bend_weft:     {type: bend, direction: weft, role: fit}
  corner_pull_1: {type: corner_pull, variant: 1, role: validation}
  corner_pull_2: {type: corner_pull, variant: 2, role: validation}

# The low-cost protocol of Wang et al. 2011 (notes sec. 3.5, Fig. 20): biaxial weight tests on
# samples cut at 0/45/90 deg bias and drapes over a table edge; a fourth bias (22.5 deg) held out.
wang_experiments:
  biaxial_0:   {type: biaxial, bias_deg: 0, role: fit}
  biaxial_45:  {type: biaxial, bias_deg: 45, role: fit}
  biaxial_90:  {type: biaxial, bias_deg: 90, role: fit}
  drape_0:     {type: drape, bias_deg: 0, role: fit}
  drape_45:    {type: drape, bias_deg: 45, role: fit}
  drape_90:    {type: drape, bias_deg: 90, role: fit}
  biaxial_22:  {type: biaxial, bias_deg: 22.5, role: validation}

# The pokes of the virtual pillow (Bickel et al. 2009; notes ch. 4): probe disc, site on the top
# face (m, from its centre), depths (m). A small set for make run; config/examples/pillow.yaml
# has the notes' 48 examples.
tissue_experiments:
  poke_01: {probe_diameter_m: 0.01, site_m: [-0.03, -0.03], depths_m: [0.002, 0.004, 0.006], role: fit}
  poke_02: {probe_diameter_m: 0.02, site_m: [0.0, -0.03], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_03: {probe_diameter_m: 0.03, site_m: [0.03, -0.03], depths_m: [0.003, 0.006, 0.009], role: fit}
  poke_04: {probe_diameter_m: 0.01, site_m: [-0.03, 0.0], depths_m: [0.002, 0.004, 0.006], role: fit}
  poke_05: {probe_diameter_m: 0.02, site_m: [0.0, 0.0], depths_m: [0.003, 0.006, 0.009], role: validation}
  poke_06: {probe_diameter_m: 0.03, site_m: [0.03, 0.0], depths_m: [0.003, 0.006, 0.009], role: fit}

fit:
  divisions: 10          # fitting grid: about (divisions+1)^2 vertices over the sample
  max_knots: 3           # control points per stiffness curve (insertion stops there)
  optimizer: ipopt       # CasADi nlpsol plugin
  max_iter: 40
  frames_per_experiment: 9   # the fit uses this many frames per experiment, evenly spaced (0 = all)
  posterior:
    walkers: 32
    steps: 800
    burn: 300

# Stage diagnose (docs/diagnose.md): runs on every specimen with a diagnose: block.
diagnose:
  baseline: {model: stvk, isotropic: true, bending_isotropic: true}
  divisions: 8
  frames_per_experiment: 12

specimens:
  gray-interlock:
    kind: cloth
    models: [spring, soft_constraints, stvk, wang]   # wang: the Wang et al. 2011 table on Miguel's tests
    world:
      truth: gray-interlock   # a shipped Wang et al. 2011 table, or a path to any table .json
      divisions: 20
      seed: 11
      noise: {position_m: 3.0e-4, force_rel: 0.01, force_offset_N: 0.005}
      protocol: {max_force_N: 1.5, cycles: 3, frames_per_ramp: 4}
      effects: []
  synthetic-stvk:
    kind: cloth
    world:
      truth: {synthetic: stvk_nonlinear}
      divisions: 20
      seed: 12
      noise: {position_m: 3.0e-4, force_rel: 0.01, force_offset_N: 0.005}
      protocol: {max_force_N: 1.5, cycles: 3, frames_per_ramp: 4}
      effects: []
  # The Wang et al. 2011 protocol on denim (its table is stable as an energy as shipped), fitted by
  # both families (the Wang table; Miguel's soft_constraints, stvk). Coarse for make run: 6 tests per
  # sample (bottom 0/300/600 g x side 0/400 g, not the paper's 7 x 5) on a 16-division world
  # (config/examples/wang-gray-interlock.yaml has the full protocol). No spring model: its springs
  # run along the fitting grid's lines, which are the threads only for a sample cut at 0 or 90 deg.
  wang-denim:
    kind: cloth
    protocol: wang2011
    models: [wang, soft_constraints, stvk]
    world:
      truth: {table: 11oz-black-denim, form: energy}
      seed: 31
      noise: {position_m: 4.0e-4, force_rel: 0.01, force_offset_N: 0.005}
      wang2011: {divisions: 16, drape_divisions: 20, bottom_g: [0, 300, 600], side_g: [0, 400]}
  # A specimen with a hidden effect: isotropic linear St.VK plus a warp/weft difference the
  # diagnosis must find blind (only rig/virtual reads world:).
  hidden-anisotropy:
    kind: cloth
    experiments: [stretch_warp, stretch_weft, shear, corner_pull_1]
    models: [stvk]
    diagnose: {}
    world:
      truth: {synthetic: stvk_isotropic}
      divisions: 16
      seed: 13
      noise: {position_m: 3.0e-4, force_rel: 0.01, force_offset_N: 0.005}
      protocol: {max_force_N: 1.5, cycles: 3, frames_per_ramp: 3, hold_frames: 2, rate_factors: [1, 3, 1]}
      effects: [{cause: anisotropy, magnitude: 1.0}]
  # A soft solid: a foam pillow with a stiff inclusion on a plate, poked by disc probes.
  pillow:
    kind: solid
    world:
      shape: pillow
      truth: foam_pillow
      elements: 3000          # the world's own tet mesh (the fitter's has 1,805)
      seed: 21
      plate: contact
      markers: 40
      noise: {position_m: 3.0e-4, force_rel: 0.02, force_offset_N: 0.01, reading_counts: 2.0, miss_rate: 0.03, tilt_rad: 0.02}
      effects: []
    tetrahedralize: {elements: 1805, epsilon_rel: 5.0e-3, tolerance_rel: 0.3}
    # the solid diagnosis (docs/diagnose.md, "Solid specimens"). The truth has both stiffening and
    # an inclusion; on the five fitting pokes it names strain_stiffening (gain 25%) and misses the
    # inclusion (2%), whose ball it fits but cannot confirm held out, so it suggests three pokes
    # where the ball would show. followup_rounds: the virtual rig captures them and the pillow is
    # diagnosed again, twice (results/pillow/followup/; docs/diagnose.md, "Follow-up pokes"): on
    # eleven pokes it names heterogeneity (the ball 10.5 mm from the inclusion) and
    # strain_stiffening (~8 min of the run: 5 CPU-minutes for the last diagnosis).
    diagnose: {solid: {followup_rounds: 2}}
