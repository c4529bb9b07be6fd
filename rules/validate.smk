# Every model's fit against every bundle of the specimen (held-out ones included).
rule validate:
    input:
        fits=lambda w: fits(w.specimen),
        posteriors=lambda w: posteriors(w.specimen),
        bundles=lambda w: bundles(w.specimen),
        tets=lambda w: tet_mesh(w.specimen),
    output:
        validation="results/{specimen}/validation.json",
        table="results/{specimen}/plots/validation_table.png",
    params:
        plots=lambda w, output: Path(output.table).parent,
        tets=lambda w: tets_arg(w.specimen),
        fit_config=fit_config(config),
    log:
        "logs/validate/{specimen}.log",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim validate --fits {input.fits:q} --out {output.validation:q} {params.tets} "
        "--fit-config {params.fit_config:q} "
        "--plots {params.plots:q} {input.bundles:q} > {log:q} 2>&1"
