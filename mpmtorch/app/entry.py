"""The one way the console scripts start: register the typed configs (one schema per option), let Hydra compose, run,
report.

Bad input (a config value, a checkpoint, a file) ends the process with a one-line message instead of a traceback.
"""

from __future__ import annotations

from typing import Callable

from omegaconf import DictConfig

from .config import register_configs


def hydra_main(prog: str, config_name: str, run: Callable[[DictConfig, str], dict],
               summary: Callable[[dict, str], str]) -> None:
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from hydra.errors import InstantiationException

    register_configs()

    @hydra.main(version_base="1.3", config_path="../configs", config_name=config_name)
    def _main(cfg: DictConfig):
        out_dir = HydraConfig.get().runtime.output_dir
        try:
            metrics = run(cfg, out_dir)
        # ConfigError, CheckpointError, RunDirectoryError included; InstantiationException: a `_target_` that does not
        # import or whose arguments do not fit it.
        except (ValueError, FileNotFoundError, InstantiationException) as exc:
            raise SystemExit(f"{prog}: {exc}") from None
        print(f"{prog}: {summary(metrics, out_dir)}")
        return metrics.get("loss")

    _main()
