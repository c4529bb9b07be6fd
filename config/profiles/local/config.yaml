# snakemake --profile config/profiles/local : one machine, two cores.
cores: 2
printshellcmds: true
keep-going: false
