# The paper's protocol on the real robot's release (doi:10.17617/3.ZT6K7P on
# Edmond, the Max Planck data repository), on exactly the paper's files:
#
#   snakemake -j2 --configfile workflow/config/real.yaml
#
# overlays config.yaml (add workflow/config/paper.yaml after it for the
# paper's training budgets). Results go to results/edmond/, beside (never
# mixed with) the emulator's results/emulator/. Downloads (about 1.5 GB in
# all) are cached in data.edmond.cache_dir and fetched once.
data:
  source: edmond
  datasets: [Sines, GPs]
  splits: release     # the published split files, as they are
  twin: release       # the published simulated twin (Sim_Sines_*); GPs has none and is simulated
  edmond:
    # The release publishes no checksums; each download is checked against
    # the MD5 that Dataverse lists for it. After a first download, pin the
    # sha256 values that results/edmond/manifest.json records here, so that
    # any later change of a file on the server is refused. Until then the
    # log and the report say, in one line, which files were not pinned.
    sha256:
      Sines_full.npz: null
      Sines_training.npz: null
      Sines_validation.npz: null
      Sines_test_iid.npz: null
      Sines_test_transfer_1.npz: null
      Sines_test_transfer_2.npz: null
      Sines_test_transfer_3.npz: null
      GPs_full.npz: null
      GPs_training.npz: null
      GPs_validation.npz: null
      GPs_test_iid.npz: null
      GPs_test_transfer_1.npz: null
      GPs_test_transfer_2.npz: null
      GPs_test_transfer_3.npz: null
      Sim_Sines_full.npz: null
      Sim_Sines_training.npz: null
      Sim_Sines_validation.npz: null
      Sim_Sines_test_iid.npz: null
      Sim_Sines_test_transfer_1.npz: null
      Sim_Sines_test_transfer_2.npz: null
      Sim_Sines_test_transfer_3.npz: null
