from ddsim.config import rig_spec


# The virtual rig measures one experiment on a virtual specimen (world: block).
rule rig:
    output:
        directory("results/{specimen}/measured/{experiment}"),
    params:
        spec=lambda w: rig_spec(config, w.specimen, w.experiment),
    wildcard_constraints:
        specimen=one_of(VIRTUAL),
    log:
        "logs/rig/{specimen}.{experiment}.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=30,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim rig --specimen-json {params.spec:q} --experiment {wildcards.experiment} "
        "--out {output:q} > {log:q} 2>&1"
