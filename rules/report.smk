# One HTML report over all specimens, after every validation.
rule report:
    input:
        validations=expand("results/{specimen}/validation.json", specimen=config["specimens"]),
        diagnoses=expand("results/{specimen}/diagnosis.json", specimen=diagnosed(config)),
    output:
        "results/report.html",
    params:
        specimen_dirs=lambda w, input: [Path(v).parent for v in input.validations],
    log:
        "logs/report.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/report.yaml"
    shell:
        "ddsim report --out {output:q} {params.specimen_dirs:q} > {log:q} 2>&1"
