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
      posterior:
        type: object
        additionalProperties: false
        default: {}
        properties:
          walkers: {type: integer, minimum: 2, default: 32}
          steps: {type: integer, minimum: 1, default: 1200}
          burn: {type: integer, minimum: 0, default: 400}
  specimens:
    type: object
    minProperties: 1
    propertyNames: {$ref: "#/$defs/name"}
    additionalProperties: {$ref: "#/$defs/specimen"}

$defs:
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
      world: {$ref: "#/$defs/world"}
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
          - description: "an object {synthetic: NAME} with optional numeric parameter overrides"
            type: object
            required: [synthetic]
            properties:
              synthetic: {type: string, minLength: 1}
            additionalProperties: {type: number}
      divisions: {description: world mesh divisions per side, type: integer, minimum: 4, default: 24}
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
            magnitude: {type: number}
