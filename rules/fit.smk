from ddsim.config import fit_config


# One material model fitted to the specimen's fitting bundles, with its posterior.
rule fit:
    input:
        bundles=lambda w: bundles(w.specimen, role="fit"),
        tets=lambda w: tet_mesh(w.specimen),
    output:
        fit="results/{specimen}/fit/{model}.json",
        posterior="results/{specimen}/fit/{model}.posterior.npz",
    params:
        fit_config=fit_config(config),
        plots=lambda w, output: Path(output.fit).parent.parent / "plots",
        tets=lambda w: tets_arg(w.specimen),
    log:
        "logs/fit/{specimen}.{model}.log",
    threads: 2
    resources:
        mem_mb=4000,
        runtime=120,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim fit --model {wildcards.model} --fit-config {params.fit_config:q} "
        "--out {output.fit:q} --posterior {output.posterior:q} --plots {params.plots:q} {params.tets} --threads {threads} "
        "{input.bundles:q} > {log:q} 2>&1"
