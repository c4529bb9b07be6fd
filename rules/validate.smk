# Every model's fit against every bundle of the specimen (held-out ones included).
rule validate:
    input:
        fits=lambda w: fits(w.specimen),
        bundles=lambda w: bundles(w.specimen),
    output:
        validation="results/{specimen}/validation.json",
        table="results/{specimen}/plots/validation_table.png",
    params:
        plots=lambda w, output: Path(output.table).parent,
    log:
        "logs/validate/{specimen}.log",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim validate --fits {input.fits:q} --out {output.validation:q} "
        "--plots {params.plots:q} {input.bundles:q} > {log:q} 2>&1"
