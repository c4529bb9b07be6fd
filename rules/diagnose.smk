from ddsim.config import diagnose_config, followup_rounds, world_spec


# What the baseline model gets wrong on a specimen, the named cause, the extended model and its
# held-out gain (docs/diagnose.md); on a virtual solid with followup_rounds, after the last round
# of follow-up pokes.
rule diagnose:
    input:
        bundles=lambda w: bundles(w.specimen, role="fit"),
        tets=lambda w: tet_mesh(w.specimen),      # a solid's fitting mesh (rule tetrahedralize)
        followups=lambda w: followup_dirs(w.specimen, followup_rounds(config, w.specimen)),
    output:
        json="results/{specimen}/diagnosis.json",
        md="results/{specimen}/diagnosis.md",
    params:
        config=lambda w: diagnose_config(config, w.specimen),
        plots=lambda w, output: Path(output.json).parent / "plots",
        tets=lambda w: tets_arg(w.specimen),
        followups=lambda w, input: followup_args(input.followups),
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
        "--plots {params.plots:q} {params.tets} {params.followups} {input.bundles:q} > {log:q} 2>&1"


# The diagnosis before follow-up round r+1: its followup block says where to poke next.
rule diagnose_round:
    input:
        bundles=lambda w: bundles(w.specimen, role="fit"),
        tets=lambda w: tet_mesh(w.specimen),
        followups=lambda w: followup_dirs(w.specimen, int(w.r)),
    output:
        json="results/{specimen}/followup/diagnosis_{r}.json",
        md="results/{specimen}/followup/diagnosis_{r}.md",
    params:
        config=lambda w: diagnose_config(config, w.specimen),
        plots=lambda w: f"results/{w.specimen}/followup/plots_{w.r}",
        tets=lambda w: tets_arg(w.specimen),
        followups=lambda w, input: followup_args(input.followups),
    wildcard_constraints:
        specimen=one_of(VIRTUAL),
        r=r"\d+",
    log:
        "logs/diagnose/{specimen}.round_{r}.log",
    threads: 1
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim diagnose --config {params.config:q} --out {output.json:q} --md {output.md:q} "
        "--plots {params.plots:q} {params.tets} {params.followups} {input.bundles:q} > {log:q} 2>&1"


# The virtual rig captures the pokes that the previous round's diagnosis suggests (none: an empty round).
rule followup:
    input:
        lambda w: f"results/{w.specimen}/followup/diagnosis_{int(w.r) - 1}.json",
    output:
        directory("results/{specimen}/followup/round_{r}"),
    params:
        spec=lambda w: world_spec(config, w.specimen),
    wildcard_constraints:
        specimen=one_of(VIRTUAL),
        r=r"[1-9]\d*",
    log:
        "logs/followup/{specimen}.round_{r}.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=30,
    conda:
        "../envs/mechanics.yaml"
    shell:
        "ddsim followup --diagnosis {input:q} --specimen-json {params.spec:q} --out {output:q} > {log:q} 2>&1"
