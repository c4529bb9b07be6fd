# snakemake --profile config/profiles/cluster : a template for a Slurm cluster.
# Needs the executor plugin (pip install snakemake-executor-plugin-cluster-generic)
# and conda on the nodes; each job is submitted with sbatch, sized by the rule's
# threads: and resources: (mem_mb, runtime in minutes). Adapt partition/account.
executor: cluster-generic
cluster-generic-submit-cmd: >-
  mkdir -p logs/slurm &&
  sbatch --parsable
  --job-name=ddsim-{rule}
  --cpus-per-task={threads}
  --mem={resources.mem_mb}
  --time={resources.runtime}
  --output=logs/slurm/{rule}-%j.out
jobs: 50
software-deployment-method: conda
default-resources:
  mem_mb: 2000
  runtime: 60
latency-wait: 60
restart-times: 1
printshellcmds: true
keep-going: true
