# A measured specimen's own bundle (one subfolder of its measured: folder),
# validated and copied into results/ so later stages never read the user's folder.
rule import_measured:
    input:
        src=lambda w: EXPERIMENTS[w.specimen][w.experiment]["source"],
    output:
        directory("results/{specimen}/measured/{experiment}"),
    wildcard_constraints:
        specimen=one_of(MEASURED),
    log:
        "logs/import/{specimen}.{experiment}.log",
    threads: 1
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim import --src {input.src:q} --out {output:q} > {log:q} 2>&1"
