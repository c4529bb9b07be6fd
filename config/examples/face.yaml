# A virtual face (Bickel et al. 2009; notes ch. 4): a soft tissue layer 12-25 mm thick (nose ridge,
# two cheek bumps) glued on a rigid dome-shaped skull, with a stiff ellipsoidal inclusion under the
# right cheek, poked by disc probes along the skin's normal. 16 pokes x 3 depths = 48 example
# deformations, 4 pokes held out for validation; the fitting mesh has the notes' 8,261 elements.
#   snakemake -c2 --configfile config/examples/face.yaml results/face/measured/face_01
#   snakemake -c2 --configfile config/examples/face.yaml results/face/tet.vtu
#   snakemake -c2 --configfile config/examples/face.yaml results/face/validation.json
# Sites are [x, y] (m) on the skin from the centre of the 100 x 120 mm footprint (x across, y
# chin to brow), each disc inside the footprint by 1.3 radii (rig.virtual.tissue.mesh.locate_above).
# Depths stay under ~40 % of the local thickness (12 mm at the thinnest sites).
# SI units (m, N, s, kg). See docs/tissue.md.
seed: 2012

tissue_experiments:
  face_01: {probe_diameter_m: 0.01, site_m: [0.0, -0.005], depths_m: [0.0015, 0.003, 0.0045], role: fit, description: nose ridge}
  face_02: {probe_diameter_m: 0.015, site_m: [0.0, 0.025], depths_m: [0.0015, 0.003, 0.0045], role: fit, description: brow}
  face_03: {probe_diameter_m: 0.02, site_m: [0.0, -0.035], depths_m: [0.0015, 0.003, 0.0045], role: fit, description: chin}
  face_04: {probe_diameter_m: 0.01, site_m: [-0.03, -0.015], depths_m: [0.0015, 0.003, 0.0045], role: validation, description: left cheek}
  face_05: {probe_diameter_m: 0.015, site_m: [0.03, -0.015], depths_m: [0.0015, 0.003, 0.0045], role: fit, description: "right cheek, over the inclusion"}
  face_06: {probe_diameter_m: 0.02, site_m: [-0.025, 0.02], depths_m: [0.0015, 0.003, 0.0045], role: fit}
  face_07: {probe_diameter_m: 0.01, site_m: [0.025, 0.02], depths_m: [0.0015, 0.003, 0.0045], role: fit}
  face_08: {probe_diameter_m: 0.015, site_m: [-0.02, -0.04], depths_m: [0.0015, 0.003, 0.0045], role: fit}
  face_09: {probe_diameter_m: 0.02, site_m: [0.02, -0.04], depths_m: [0.0015, 0.003, 0.0045], role: validation}
  face_10: {probe_diameter_m: 0.01, site_m: [0.015, 0.04], depths_m: [0.0015, 0.003, 0.0045], role: fit}
  face_11: {probe_diameter_m: 0.015, site_m: [-0.015, 0.04], depths_m: [0.0015, 0.003, 0.0045], role: validation}
  face_12: {probe_diameter_m: 0.02, site_m: [0.035, 0.0], depths_m: [0.0015, 0.003, 0.0045], role: fit}
  face_13: {probe_diameter_m: 0.01, site_m: [-0.035, 0.0], depths_m: [0.0015, 0.003, 0.0045], role: fit}
  face_14: {probe_diameter_m: 0.015, site_m: [0.015, -0.02], depths_m: [0.0015, 0.003, 0.0045], role: validation, description: beside the inclusion}
  face_15: {probe_diameter_m: 0.02, site_m: [-0.015, 0.005], depths_m: [0.0015, 0.003, 0.0045], role: fit}
  face_16: {probe_diameter_m: 0.01, site_m: [0.038, -0.03], depths_m: [0.0015, 0.003, 0.0045], role: fit}

specimens:
  face:
    kind: solid
    world:
      shape: face
      # face_tissue: E 8 kPa, nu 0.45, strain stiffening, inclusion of ratio 5 at [0.03, -0.015, 0.03] m;
      # or {preset: face_tissue, youngs_modulus_Pa: ..., inclusion: {stiffness_ratio: ...}}
      truth: face_tissue
      elements: 15000          # the world's own mesh (~1.8x the fitter's: at 33,000 one poke took minutes per depth here); the skull side is glued (plate: does not apply)
      seed: 41
      markers: 60
      noise: {position_m: 3.0e-4, force_rel: 0.02, force_offset_N: 0.01, reading_counts: 2.0, miss_rate: 0.03, tilt_rad: 0.02}
      effects: []
    tetrahedralize: {elements: 8261}    # the fitting mesh (Bickel et al.: 8,261 elements for the face)
