"""Every file that crosses a boundary between the parts, one module per format.

    calib             calib.yaml: the lens calibration (homing-calibrate -> deploy, train, sitl)
    learning_flight   the learning-flight folder (recorder, sitl -> homing-train)
    homing_log        homing.jsonl: the flight log of homing-onboard (-> replay, homing-eval)
    truth             truth.jsonl: the simulator's true pose (homing-sitl run -> mission tools)
    config            the TOML configuration files of the command-line programs
    jsonl             the one JSON-lines reader and appender the JSONL formats share
    text              the one whole-file text reader (errors name the file)
    cli, progress     the command-line layer of every console script (subcommands, exit
                      codes, usage errors; the progress bar), here so that sitl may use it

sitl imports these (and deploy's conventions and lens), nothing else of deploy, so a format
module imports only the standard library, numpy, yaml and homing.deploy.conventions / .lens
(cv2 only inside the calls that write or read PNG frames).
"""
