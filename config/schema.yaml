# JSON Schema of config/config.yaml, used by ddsim.config (snakemake.utils.validate).
# Every object is closed (additionalProperties: false) so a misspelt key is an
# error, not a silently ignored setting. Defaults are filled in on validation.
$schema: "https://json-schema.org/draft/2020-12/schema"
description: ddsim pipeline configuration (SI units)
type: object
additionalProperties: false
required: [specimens]
properties:
  seed:
    description: seed of the fitting stages (the virtual world has its own per specimen)
    type: integer
    default: 2012
  models:
    description: material models fitted to every specimen (a specimen may override)
    $ref: "#/$defs/models"
    default: [spring, soft_constraints, stvk]
  cloth_experiments:
    description: the experiment catalog of virtual specimens, by name
    type: object
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/experiment"}
    default: {}
  wang_experiments:
    description: "the experiment catalog of virtual cloth specimens with protocol: wang2011 (Wang et al. 2011, notes sec. 3.5), by name"
    type: object
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/wang_experiment"}
    default: {}
  tissue_experiments:
    description: the poke catalog of virtual solid specimens, by name (one bundle per poke)
    type: object
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/tissue_experiment"}
    default: {}
  fit:
    type: object
    additionalProperties: false
    default: {}
    properties:
      divisions: {description: fitting grid divisions per side, type: integer, minimum: 2, default: 12}
      max_knots: {description: control points per stiffness curve, type: integer, minimum: 1, default: 3}
      optimizer: {description: CasADi nlpsol plugin, type: string, minLength: 1, default: ipopt}
      max_iter: {type: integer, minimum: 1, default: 40}
      frames_per_experiment: {description: 0 = all frames, type: integer, minimum: 0, default: 0}
      coarse_divisions: {description: "multilevel fit: the incremental fit (scale search, knot insertion) on this coarser grid, then each stage refined on the fitting grid; 0 = off; absent = divisions // 2 from 20 divisions up", type: integer, minimum: 0}
      posterior:
        type: object
        additionalProperties: false
        default: {}
        properties:
          walkers: {type: integer, minimum: 2, default: 32}
          steps: {type: integer, minimum: 1, default: 1200}
          burn: {type: integer, minimum: 0, default: 400}
          grid_error:
            description: "cloth: the fitting grid's discretization error as a model term c delta (delta: the predictions on a grid refined by `refine` x the divisions minus the fitting grid's; c ~ N(mean, sd) propagated, not fitted); docs/cloth.md Posterior"
            type: object
            additionalProperties: false
            properties:
              refine: {description: "divisions factor of the refined grid; 0 = off", type: integer, minimum: 0, default: 2}
              mean: {type: number, default: 1.0}
              sd: {type: number, minimum: 0, default: 1.0}
      tissue:
        description: "solid specimens' fit (ddsim/tissue/stage.py DEFAULTS; docs/tissue.md): the cloth keys above do not apply, fit.posterior does unless tissue.posterior is given"
        type: object
        additionalProperties: false
        default: {}
        properties:
          frames_per_bundle: {description: "data-driven examples per fitting bundle: evenly spaced touching frames ending at the deepest (0 = all)", type: integer, minimum: 0, default: 2}
          gamma_grid: {description: "candidates of the smoothness weight gamma of ||L p||^2, chosen by held-out-marker cross-validation", type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 1, default: [0.1, 1.0, 10.0, 100.0]}
          gamma_nu_factor: {description: "nu's smoothness weight is this times gamma (surface markers barely see nu)", type: number, exclusiveMinimum: 0, default: 10.0}
          cv_folds: {description: marker folds of the cross-validation, type: integer, minimum: 2, default: 3}
          cv_examples: {description: "examples (the deepest) the cross-validation runs on", type: integer, minimum: 1, default: 2}
          ridge: {description: "weight of the ridge to the homogeneous fit (keeps the constant mode determined)", type: number, minimum: 0, default: 1.0e-3}
          merge_radius: {description: "strain distance under which two RBF samples of an element are merged", type: number, minimum: 0, default: 2.0e-3}
          min_resolution: {description: "strain-space RBF samples: an element's sample of an example is kept where that example's data set at least this share of its best-resolved element's log E (the model resolution of the regularized fit); the rest are the regularizer's and are dropped; an element left without one takes the homogeneous fit; 0 = every sample (the notes')", type: number, minimum: 0, maximum: 1, default: 0.1}
          rbf_polynomial: {description: "polynomial term of the strain-space RBF phi(r) = r: none (the notes' bare M x M system; the default: it predicted held-out pokes better) or constant (phi = r's conditionally positive definite form: a nonlinear solve that converges more often on the synthetic bench; docs/tissue.md)", enum: [none, constant], default: none}
          load_steps: {description: Neo-Hookean load increments, type: integer, minimum: 1, default: 4}
          dd_load_steps: {description: "data-driven load increments (1: Newton from the small-strain linear state)", type: integer, minimum: 1, default: 1}
          dd_tol: {description: "data-driven Newton tolerance: last step / largest displacement", type: number, exclusiveMinimum: 0, default: 1.0e-3}
          stick: {description: "disc contact: stuck (true) or frictionless (false) tangentially", type: boolean, default: false}
          contact_margin: {description: "surface vertices within the disc radius plus this x the mean surface edge are under the disc", type: number, minimum: 0, default: 0.25}
          max_iter: {description: "iterations of the per-example Levenberg-Marquardt and of the region model's Gauss-Newton", type: integer, minimum: 1, default: 30}
          region_frames: {description: "the shallowest touching frames per fitting bundle the region model is fitted to (with region_stiffening, three depths pin its kappa down)", type: integer, minimum: 1, default: 3}
          depth_sigma_factor: {description: "region posterior: each frame's disc depth is uncertain by this x the bundle's position noise (the rig locates the probe by shaft markers); 0 = exact", type: number, minimum: 0, default: 1.0}
          region_refine: {description: "region posterior: estimate the fitting mesh's discretization error by one uniform split (8 x the elements) and sample its remainder", type: boolean, default: true}
          region_stiffening: {description: "region posterior: a free kappa with each frame's moduli x exp(kappa depth / disc radius), so the region moduli are the zero-depth limit (a stiffening truth's E_rest: covered 19/20 on three depths, 2-5/20 without; docs/tissue.md)", type: boolean, default: true}
          regions:
            description: "regions whose small-strain stiffness (and ratio to the rest) the data-driven fit reports with 90 % credible intervals; default: the top 10 % of the fitted field"
            type: object
            propertyNames: {$ref: "#/$defs/name"}
            additionalProperties:
              description: "a ball {center, radius} or an axis-aligned ellipsoid {center, radii}, in m"
              type: object
              additionalProperties: false
              required: [center]
              oneOf:
                - {required: [radius], not: {required: [radii]}, description: "radius: a ball"}
                - {required: [radii], not: {required: [radius]}, description: "radii: an ellipsoid"}
              properties:
                center: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
                radius: {type: number, exclusiveMinimum: 0}
                radii: {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 3, maxItems: 3}
          posterior:
            description: "emcee of the solid fits; keys given here override fit.posterior"
            type: object
            additionalProperties: false
            properties:
              walkers: {type: integer, minimum: 2}
              steps: {type: integer, minimum: 1}
              burn: {type: integer, minimum: 0}
  diagnose:
    description: settings of the diagnose stage (docs/diagnose.md); a specimen with a diagnose block is diagnosed
    $ref: "#/$defs/diagnose"
    default: {}
  specimens:
    type: object
    minProperties: 1
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/specimen"}

$defs:
  diagnose:
    type: object
    additionalProperties: false
    properties:
      baseline:
        description: the model the diagnosis starts from (linear curves)
        type: object
        additionalProperties: false
        properties:
          model: {description: "a Miguel et al. model, or wang (the tables of Wang et al. 2011)", enum: [stvk, soft_constraints, spring, wang], default: stvk}
          isotropic: {description: one stretch curve for warp and weft (not for wang), type: boolean, default: true}
          bending_isotropic: {description: one bending curve for warp and weft (not for wang), type: boolean, default: true}
          table:
            description: "the wang baseline's grids (docs/diagnose.md, 'The Wang tables as the baseline')"
            type: object
            additionalProperties: false
            properties:
              angles_deg: {description: "angle nodes of the membrane tables: [0] or 0 ... 90", type: array, items: {type: number, minimum: 0, maximum: 90}, minItems: 1}
              strain: {description: "Green strain nodes eps_max, the first 0", type: array, items: {type: number, minimum: 0}, minItems: 1}
              bend_angles_deg: {description: "fold-line angles of the bending curves", type: array, items: {type: number, minimum: 0, maximum: 90}, minItems: 1}
              kappa: {description: "curvature knots of the bending curves (1/m)", type: array, items: {type: number, minimum: 0}, minItems: 1}
      divisions: {description: fitting grid divisions per side, type: integer, minimum: 3}
      frames_per_experiment: {description: 0 = all frames, type: integer, minimum: 0}
      folds: {description: cross-validation blocks of frames per experiment, type: integer, minimum: 2}
      alpha: {description: screening level of the score test, type: number, exclusiveMinimum: 0, maximum: 1}
      min_gain: {description: smallest held-out gain that names a cause (fraction), type: number, minimum: 0, maximum: 1}
      z: {description: paired z of the held-out improvement needed, type: number, minimum: 0}
      max_findings: {type: integer, minimum: 1}
      max_candidates: {description: candidates fitted per round, type: integer, minimum: 1}
      patch_radius_m: {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 1}
      patch_grid: {type: integer, minimum: 2}
      max_iter: {type: integer, minimum: 1}
      bootstrap: {type: integer, minimum: 0}
      seed: {type: integer}
      solid:
        description: "solid specimens only (ddsim.diagnose.solid.DEFAULTS; docs/diagnose.md 'Solid specimens')"
        type: object
        additionalProperties: false
        properties:
          baseline: {description: "the homogeneous baseline material (min_gain 0.15 on both, docs/diagnose.md)", enum: [linear, neo_hookean], default: linear}
          depth_sigma_factor: {description: "sd of the marginalized per-frame disc depth offset, in units of the markers' position noise (0 = none)", type: number, minimum: 0}
          scan_radius_m: {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 1}
          scan_spacing_m: {type: number, exclusiveMinimum: 0}
          max_iter: {type: integer, minimum: 1}
          cv_iter: {description: LM iterations of each leave-one-poke-out refit (from the full-data fit), type: integer, minimum: 1}
          top_balls: {description: balls of the largest scores fitted on all pokes, type: integer, minimum: 1}
          followup_pokes: {description: "new pokes suggested for a localized cause the held-out test did not confirm (0 = none; docs/diagnose.md 'Follow-up pokes')", type: integer, minimum: 0}
          followup_spacing_m: {description: the follow-up scan's site spacing and the least distance to an existing site, type: number, exclusiveMinimum: 0}
          followup_min_bic_drop: {description: the in-sample BIC drop at which a rejected localized cause gets follow-up pokes, type: number}
          followup_rounds: {description: "virtual solid specimens: rounds in which the DAG captures the suggested follow-up pokes on the virtual rig and diagnoses again (0 = none; docs/diagnose.md 'Follow-up pokes')", type: integer, minimum: 0}
          candidates: {type: array, items: {enum: [heterogeneity, strain_stiffening, force_sensor_offset]}}
  name:
    description: a specimen, experiment or model name (also a path component)
    type: string
    pattern: "^[A-Za-z0-9][A-Za-z0-9_-]*$"

  models:
    type: array
    items: {$ref: "#/$defs/name"}
    minItems: 1
    uniqueItems: true

  experiment:
    type: object
    additionalProperties: false
    required: [type, role]
    properties:
      type: {enum: [stretch, shear, bend, corner_pull]}
      direction: {enum: [warp, weft]}
      variant: {type: integer, minimum: 1}
      support: {description: "bend: table_edge (pushed over a table edge, the default) or clamp (cantilevered from a clamp that tilts; rig/virtual/protocols.py)", enum: [table_edge, clamp]}
      role: {description: "fit: used to fit; validation: held out", enum: [fit, validation]}
      description: {type: string}

  wang_experiment:
    description: "one sample of the Wang et al. 2011 protocol (rig/virtual/wang_protocol.py): biaxial: 400 mm square, 7 bottom x 5 side weights (35 frames); drape: a 200 x 50 mm strip advanced over a table edge"
    type: object
    additionalProperties: false
    required: [type, bias_deg, role]
    properties:
      type: {enum: [biaxial, drape]}
      bias_deg: {description: "angle of the warp from the sample's u edge (0, 45, 90 in the paper)", type: number, minimum: -90, maximum: 180}
      role: {description: "fit: used to fit; validation: held out", enum: [fit, validation]}
      description: {type: string}

  specimen:
    type: object
    additionalProperties: false
    required: [kind]
    # ddsim.config names these descriptions when neither or both are given
    oneOf:
      - {required: [world], description: "world: (the virtual rig measures it)"}
      - {required: [measured], description: "measured: (a folder of your own bundles)"}
    properties:
      kind: {enum: [cloth, solid]}
      protocol:
        description: "virtual cloth: miguel2012 (cloth_experiments, the default) or wang2011 (wang_experiments)"
        enum: [miguel2012, wang2011]
      world:
        description: "the virtual rig's world: #/$defs/world for kind cloth, #/$defs/solid_world for kind solid"
        type: object
      tetrahedralize:
        description: the fitting tet mesh of a solid specimen (stage tetrahedralize)
        type: object
        additionalProperties: false
        properties:
          elements: {description: target number of tetrahedra, type: integer, minimum: 50, default: 1805}
          tolerance_rel: {description: accepted relative deviation from elements, type: number, exclusiveMinimum: 0, maximum: 0.5, default: 0.1}
          epsilon_rel: {description: fTetWild envelope, relative to the bounding box diagonal, type: number, exclusiveMinimum: 0, maximum: 0.1, default: 1.0e-3}
          seed: {description: "fTetWild's seed (ddsim.fetwild_seed: the same surface, config and seed give the same mesh)", type: integer, minimum: 0, default: 0}
      measured:
        description: folder with one bundle subfolder per experiment; relative to the config file
        type: string
        minLength: 1
      experiments:
        description: run only these experiments (names in cloth_experiments, or measured subfolders)
        type: array
        items: {$ref: "#/$defs/name"}
        minItems: 1
        uniqueItems: true
      models:
        description: overrides the top-level models for this specimen
        $ref: "#/$defs/models"
      diagnose:
        description: run the diagnose stage on this specimen; keys override the top-level diagnose block
        $ref: "#/$defs/diagnose"
    if: {properties: {kind: {const: solid}}, required: [kind]}
    then:
      properties:
        world: {$ref: "#/$defs/solid_world"}
        tetrahedralize: {default: {}}
    else:
      properties:
        world: {$ref: "#/$defs/world"}
        tetrahedralize: {not: {}, description: "only for kind: solid"}

  tissue_experiment:
    description: one poke of a disc probe (Bickel et al. 2009); frame 0 is the rest, then one frame per depth
    type: object
    additionalProperties: false
    required: [probe_diameter_m, site_m, depths_m, role]
    properties:
      type: {const: probe, default: probe}
      probe_diameter_m: {description: disc diameter (m), type: number, exclusiveMinimum: 0, maximum: 0.1}
      site_m:
        description: "[x, y] (m) of the poked point on the top surface, from the footprint's centre"
        type: array
        items: {type: number, minimum: -0.1, maximum: 0.1}
        minItems: 2
        maxItems: 2
      depths_m:
        description: disc travel past first contact at each frame (m), increasing
        type: array
        items: {type: number, exclusiveMinimum: 0, maximum: 0.03}
        minItems: 1
      tilt_rad: {description: deliberate tilt of the probe from the surface normal, type: number, minimum: 0, maximum: 0.6, default: 0.0}
      role: {description: "fit: used to fit; validation: held out", enum: [fit, validation]}
      description: {type: string}

  solid_world:
    description: the virtual tissue rig's world (rig/virtual/tissue) for one solid specimen
    type: object
    additionalProperties: false
    properties:
      shape: {description: "pillow: 120 x 120 x 60 mm on a plate; face: a 12-25 mm tissue layer glued on a skull", enum: [pillow, face], default: pillow}
      truth:
        description: "a preset name (foam_pillow, face_tissue; homogeneous_foam: foam_pillow without stiffening or inclusion, the base for world.effects) or {preset, overrides}; the shape's preset when absent"
        oneOf:
          - {type: string, enum: [foam_pillow, face_tissue, homogeneous_foam]}
          - type: object
            additionalProperties: false
            properties:
              preset: {enum: [foam_pillow, face_tissue, homogeneous_foam]}
              youngs_modulus_Pa: {description: small-strain Young's modulus, type: number, exclusiveMinimum: 0}
              poisson_ratio: {type: number, exclusiveMinimum: -1, exclusiveMaximum: 0.5}
              density_kg_m3: {type: number, exclusiveMinimum: 0}
              stiffening:
                description: "psi += mu alpha / (2 beta) (exp(beta s) - 1 - beta s), s = I1 - 3 - 2 ln J"
                type: object
                additionalProperties: false
                properties:
                  alpha: {type: number, minimum: 0}
                  beta: {type: number, exclusiveMinimum: 0}
              inclusion:
                description: a stiff ellipsoid (world frame, m)
                type: object
                additionalProperties: false
                properties:
                  center_m: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
                  radii_m: {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 3, maxItems: 3}
                  stiffness_ratio: {type: number, exclusiveMinimum: 0}
                  width_rel: {type: number, exclusiveMinimum: 0}
      elements: {description: tetrahedra of the world's own mesh (finer than any fitting mesh), type: integer, minimum: 48, default: 12000}
      seed: {type: integer, default: 0}
      plate: {description: "pillow on its plate: contact (one-sided, base does not slip), sliding (bilateral, frictionless) or fixed (glued); shape face ignores it (its skull side is always glued, clip skull)", enum: [contact, sliding, fixed], default: contact}
      markers: {description: surface markers, type: integer, minimum: 1, maximum: 500, default: 40}
      noise:
        type: object
        additionalProperties: false
        default: {}
        properties:
          position_m: {description: marker (surface and shaft) position noise, type: number, minimum: 0, default: 3.0e-4}
          force_rel: {description: relative gain noise of the force sensor, type: number, minimum: 0, default: 0.02}
          force_offset_N: {description: std of the sensor's constant bias, type: number, minimum: 0, default: 0.01}
          reading_counts: {description: std of the raw reading (counts), type: number, minimum: 0, default: 2.0}
          miss_rate: {description: chance that a visible marker is missed in a frame, type: number, minimum: 0, maximum: 0.5, default: 0.03}
          tilt_rad: {description: std of the hand's tilt of the probe, type: number, minimum: 0, default: 0.02}
      probe:
        type: object
        additionalProperties: false
        default: {}
        properties:
          rim_m: {description: fillet radius of the disc's edge, type: number, exclusiveMinimum: 0, default: 1.0e-3}
          max_step_m: {description: largest depth increment of one solve, type: number, exclusiveMinimum: 0, default: 1.0e-3}
          hover_m: {description: distance of the disc from the surface in the rest frame, type: number, exclusiveMinimum: 0, default: 5.0e-3}
      effects:
        description: "hidden effects on an effect-free truth (homogeneous_foam): rig.virtual.effects.SOLID_RANGES, docs/diagnose.md 'Solid specimens'"
        type: array
        default: []
        items:
          type: object
          additionalProperties: false
          required: [cause]
          properties:
            cause: {enum: [heterogeneity, strain_stiffening]}
            magnitude: {description: "heterogeneity: stiffness factor - 1 inside the inclusion; strain_stiffening: the stiffening alpha", type: number, minimum: 0}
            center_m: {description: "heterogeneity: inclusion centre [x, y, z] (m); default drawn from seed in the top half", type: array, items: {type: number}, minItems: 3, maxItems: 3}
            radii_m: {description: "heterogeneity: ellipsoid radii (m)", type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 3, maxItems: 3}
            width_rel: {type: number, exclusiveMinimum: 0}
            seed: {description: "heterogeneity: seed of the centre (default: the world's)", type: integer}
            beta: {description: "strain_stiffening: the exponent's beta", type: number, exclusiveMinimum: 0}

  world:
    description: the virtual rig's world for one specimen (ground truth, sensors, protocol)
    type: object
    additionalProperties: false
    required: [truth]
    properties:
      truth:
        oneOf:
          - description: "a string: a shipped material name or a path to a table .json (relative to the config file)"
            type: string
            minLength: 1
          - description: "an object {synthetic: NAME} with optional numeric parameter overrides, or a table read in a chosen form {table: NAME-or-path, form: secant (ARCSim's, as the string form) | energy (the conservative `wang` model of ddsim.cloth.wang), angle_scale: scale of the rows' angle variation, check_strain: Green strain up to which the energy must be convex}"
            type: object
            if: {required: [table]}
            then:
              additionalProperties: false
              properties:
                table: {type: string, minLength: 1}
                form: {enum: [secant, energy]}
                angle_scale: {type: number, minimum: 0}
                check_strain: {type: number, minimum: 0}
            else:
              required: [synthetic]
              properties:
                synthetic: {type: string, minLength: 1}
              additionalProperties: {type: number}
      divisions: {description: world mesh divisions per side, type: integer, minimum: 4, default: 24}
      wang2011:
        description: "protocol wang2011 only (rig/virtual/wang_protocol.py DEFAULTS; world.divisions does not apply)"
        type: object
        additionalProperties: false
        properties:
          divisions: {description: world mesh divisions per side of the 400 mm sample (default 64), type: integer, minimum: 4}
          drape_divisions: {description: world mesh divisions along the 200 mm drape strip (default 40), type: integer, minimum: 4}
          bottom_g: {description: "bottom weights, g (default 0, 100, ..., 600)", type: array, items: {type: number, minimum: 0}, minItems: 1}
          side_g: {description: "weights on each side, g (default 0, 100, ..., 400)", type: array, items: {type: number, minimum: 0}, minItems: 1}
          bottom_clips: {description: small clips along the bottom edge (default 5), type: integer, minimum: 1}
          side_clips: {description: small clips along each side edge (default 4), type: integer, minimum: 1}
          overhangs_mm: {description: "drape overhangs, mm (default 10, 20, 35, 50, 70, 100)", type: array, items: {type: number, minimum: 0}, minItems: 1}
          marker_spacing_m: {description: marker grid spacing (default 0.025), type: number, exclusiveMinimum: 0, maximum: 0.1}
          miss_rate: {description: fraction of markers missed per frame (default 0.02), type: number, minimum: 0, exclusiveMaximum: 1}
          substeps: {description: load steps the world takes per test (default 1), type: integer, minimum: 1}
      seed: {type: integer, default: 0}
      noise:
        type: object
        additionalProperties: false
        default: {}
        properties:
          position_m: {type: number, minimum: 0, default: 3.0e-4}
          force_rel: {type: number, minimum: 0, default: 0.01}
          force_offset_N: {type: number, minimum: 0, default: 0.005}
      protocol:
        type: object
        additionalProperties: false
        default: {}
        properties:
          max_force_N: {type: number, exclusiveMinimum: 0, default: 1.5}
          cycles: {type: integer, minimum: 1, default: 3}
          frames_per_ramp: {type: integer, minimum: 2, default: 6}
          # options (absent: the protocol above); docs/diagnose.md "Hidden effects of the virtual rig"
          hold_frames: {description: "stretch: frames held at the first peak (creep), 2 s apart", type: integer, minimum: 0}
          rate_factors:
            description: "stretch: load rate factor of each cycle (frames 2 s / factor apart), one per cycle"
            type: array
            items: {type: number, exclusiveMinimum: 0}
            minItems: 1
          loading: {description: "ramp, or step: each level reached in 0.2 s and held (a glitch, not a cause)", enum: [ramp, step]}
          step_frames: {description: "loading step: frames per held level", type: integer, minimum: 1}
      effects:
        description: hidden effects the world has and the models may lack
        type: array
        default: []
        items:
          type: object
          additionalProperties: false
          required: [cause]
          properties:
            cause:
              enum: [hysteresis, strain_stiffening, anisotropy, poisson_coupling,
                     bending_nonlinearity, bending_anisotropy, rate_dependence,
                     heterogeneity, force_sensor_offset, time_offset]
            magnitude: {description: "the cause's strength (units per cause, docs/diagnose.md); default inside its range", type: number}
            # extra keys; each applies to one cause (rig.virtual rejects it for another)
            stiffness_ratio: {description: "hysteresis: friction spring k_h / k0", type: number, exclusiveMinimum: 0}
            substeps: {description: "hysteresis: increments per load step", type: integer, minimum: 1}
            strain_ref: {description: "strain_stiffening: reference strain", type: number, exclusiveMinimum: 0}
            shear: {description: "anisotropy: shear stiffness x (1 + shear); default the magnitude", type: number, exclusiveMinimum: -1}
            curvature_ref: {description: "bending_nonlinearity: reference curvature (1/m)", type: number, exclusiveMinimum: 0}
            substep_s: {description: "rate_dependence: longest time substep (s)", type: number, exclusiveMinimum: 0}
            center_m: {description: "heterogeneity: patch centre [u, v] (m); seeded from world.seed if absent", type: array, items: {type: number, minimum: 0, maximum: 0.1}, minItems: 2, maxItems: 2}
            radius_m: {description: "heterogeneity: patch radius (m); seeded if absent", type: number, exclusiveMinimum: 0}
            edge_m: {description: "heterogeneity: width of the smooth rim (m)", type: number, minimum: 0}
            bending: {description: "heterogeneity: the patch is stiffer in bending too", type: boolean}
            cord: {description: "force_sensor_offset: only this cord's load cell (default all)", type: string}
      glitches:
        description: measurement glitches that are not causes (seeded per experiment where keys are absent)
        type: array
        items:
          type: object
          additionalProperties: false
          required: [type]
          properties:
            type: {enum: [force_dropout, marker_loss]}
            experiment: {description: only in this experiment (default every one), type: string}
            cord: {description: "force_dropout: the cord misread as zero", type: string}
            frame: {description: "force_dropout: the frame", type: integer, minimum: 0}
            first_frame: {description: "marker_loss: first lost frame", type: integer, minimum: 0}
            n_frames: {description: "marker_loss: number of lost frames", type: integer, minimum: 1}
            center_m: {description: "marker_loss: centre [u, v] (m) of the lost disc of vertices", type: array, items: {type: number, minimum: 0, maximum: 0.1}, minItems: 2, maxItems: 2}
            radius_m: {description: "marker_loss: radius of the lost disc (m)", type: number, exclusiveMinimum: 0}
