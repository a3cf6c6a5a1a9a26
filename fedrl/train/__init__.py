"""Training the defender (Algorithm 1): the configuration (:mod:`fedrl.train.config`), the run
folder with its metrics and checkpoints (:mod:`fedrl.train.runfolder`), the in-process round
loop (:mod:`fedrl.train.loop`) and the evaluation against the baselines
(:mod:`fedrl.train.evaluate`)."""
