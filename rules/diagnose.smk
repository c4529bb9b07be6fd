from ddsim.config import diagnose_config


# What the baseline model gets wrong on a specimen, the named cause, the extended
# model and its held-out gain (docs/diagnose.md).
rule diagnose:
    input:
        bundles=lambda w: bundles(w.specimen, role="fit"),
        tets=lambda w: tet_mesh(w.specimen),      # a solid's fitting mesh (rule tetrahedralize)
    output:
        json="results/{specimen}/diagnosis.json",
        md="results/{specimen}/diagnosis.md",
    params:
        config=lambda w: diagnose_config(config, w.specimen),
        plots=lambda w, output: Path(output.json).parent / "plots",
        tets=lambda w: tets_arg(w.specimen),
    log:
        "logs/diagnose/{specimen}.log",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim diagnose --config {params.config:q} --out {output.json:q} --md {output.md:q} "
        "--plots {params.plots:q} {params.tets} {input.bundles:q} > {log:q} 2>&1"
