from ddsim.config import tet_config

# Solid specimens: their fitting tet mesh (fTetWild), from the rest surface of their bundles.
SOLID = [s for s, spec in config["specimens"].items() if spec["kind"] == "solid"]


rule tetrahedralize:
    input:
        bundles=lambda w: bundles(w.specimen),
    output:
        mesh="results/{specimen}/tet.vtu",
        quality="results/{specimen}/tet.quality.json",
        plot="results/{specimen}/plots/tet.png",
    params:
        cfg=lambda w: tet_config(config, w.specimen),
    wildcard_constraints:
        specimen=one_of(SOLID),
    log:
        "logs/tetrahedralize/{specimen}.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=20,
    conda:
        "../envs/capture.yaml"
    shell:
        "ddsim tetrahedralize --tet-config {params.cfg:q} --out {output.mesh:q} "
        "--quality {output.quality:q} --plot {output.plot:q} {input.bundles:q} > {log:q} 2>&1"
