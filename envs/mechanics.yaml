# Rules rig, import_measured, fit, validate (and diagnose): the virtual rig and the mechanics.
# pip pins: the dependency closure of the ddsim core, copied from requirements.txt
# (tests/test_infra.py checks that they agree). "-e .." is relative to this file.
name: ddsim-mechanics
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python=3.11
  - pip
  - pip:
    - -e ..  # this repo: the ddsim CLI the rules call
    - attrs==26.1.0
    - casadi==3.8.2
    - contourpy==1.3.3
    - cycler==0.12.1
    - emcee==3.1.6
    - fonttools==4.69.1
    - intel-cmplr-lib-ur==2026.2.1 ; platform_machine == "x86_64"
    - intel-openmp==2026.2.1 ; platform_machine == "x86_64"
    - jsonschema==4.26.0
    - jsonschema-specifications==2025.9.1
    - kiwisolver==1.5.1
    - matplotlib==3.11.2
    - mkl==2026.2.2 ; platform_machine == "x86_64"
    - numpy==2.4.6
    - packaging==25.0
    - pillow==13.0.0
    - psutil==7.2.2
    - pyparsing==3.3.3
    - pyserial==3.5
    - python-dateutil==4.0.0
    - PyYAML==6.0.4
    - referencing==0.37.0
    - rpds-py==2026.9.1
    - scipy==1.17.1
    - tbb==2023.2.0 ; platform_machine == "x86_64"
    - tcmlib==1.6.0 ; platform_machine == "x86_64"
    - typing_extensions==4.16.0
    - tzdata==2026.6
    - umf==1.2.0 ; platform_machine == "x86_64"
