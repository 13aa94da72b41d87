"""nerfstudio's Trainer for our methods (``ns-train dualdiff3d``, ``dualdiff3d-plain``, ``dualdiff3d-train``), with
two differences at the edges of a run and none in training itself:

- an error of ours (`DualDiff3DError`) in set-up or training ends the run with ONE line on stderr,
  ``ns-train: error: <message>``, and exit status 2; ``DUALDIFF3D_DEBUG=1`` shows the traceback instead.
  nerfstudio's own errors and bugs keep their tracebacks.
- a start that fails - anywhere in set-up or in the first iteration, for any reason, a stop signal included -
  leaves the run folder as it found it (`run_folder.RunFolderGuard`): an earlier run's files byte for byte, a new
  folder not at all. config.yml is written once set-up succeeded (nerfstudio's ``train.main`` saves it before
  anything is read).
- checks that could only fail in the first iteration run in set-up: the rasterizer backend must be able to run on
  the training device.
- SIGTERM or Ctrl-C (SIGINT) during set-up: the start is undone (above) and the run ends with one line and exit
  status 2 (nerfstudio would print a traceback and exit 0). During training: the iteration in progress finishes, a
  checkpoint of the last finished iteration is written, and the run ends with one line naming it and the --load-dir
  to resume with, exit status 2; a second Ctrl-C stops at once, also with exit status 2. A stop during the final
  guard keeps the RRO result, saves it and exits 2 as well. A refinement round skipped for running out of memory or
  a non-finite refinement (RROLoop.checkpoint_request) also gets a checkpoint of its iteration; training goes on.
- ``--load-dir`` / ``--load-checkpoint``: a missing, unreadable or foreign checkpoint is one line naming the file
  (nerfstudio asserts, or fails deep inside torch.load / load_state_dict with a traceback).
- checkpoints are written atomically (a process killed while saving leaves the previous checkpoint, never a
  truncated newest one) and also hold what nerfstudio leaves out and a resumed run needs to continue exactly as an
  uninterrupted run of the same seed would (`RESUME_KEY`: the random generators and the order in which the
  datamanager draws the next training and eval images; the model saves its densification statistics itself).

The methods' TrainerConfig names this Trainer as its ``_target``; config.yml stores that class, and ns-eval,
ns-viewer and ``ns-train --load-config`` read it back like any TrainerConfig (they build only the pipeline).
"""

from __future__ import annotations

import copy
import os
import random
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Literal, Optional, Type

import numpy as np
import torch
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils import comms, writer
from nerfstudio.utils.rich_utils import CONSOLE

from dualdiff3d_ns.checkpoints import CheckpointError, checkpoint_file_name, checkpoint_path, read_checkpoint
from dualdiff3d_ns.errors import DualDiff3DError, first_line, one_line_errors, report_error
from dualdiff3d_ns.gaussian_optimizers import rebind_optimizers
from dualdiff3d_ns.paths import cannot_write
from dualdiff3d_ns.rasterize import select_backend
from dualdiff3d_ns.run_folder import RunFolderGuard
from dualdiff3d_ns.rro.datamanager import RRODatamanager, RRODatamanagerConfig
from dualdiff3d_ns.rro.pipeline import RROPipeline, RROPipelineConfig

CONFIG_FILE = "config.yml"
RESUME_KEY = "resume"
"""Our addition to a checkpoint: the state an exact resume needs beyond nerfstudio's (see resume_state)."""
TWIN_KEY = "plain_twin_fork"
"""Our addition to a checkpoint of the RRO phase: the in-memory state the plain twin starts from (a second copy of the
scene as the plain phase left it, with its optimizer state: the checkpoint about doubles)."""


class TrainingInterrupted(DualDiff3DError):
    """SIGTERM / SIGINT stopped training; the message names the checkpoint written and how to resume."""


class RunFolderError(DualDiff3DError, OSError):
    """The run folder cannot be written (a file in its place, no permission)."""


class _StartSignal(KeyboardInterrupt):
    """SIGTERM during set-up, raised like Ctrl-C's KeyboardInterrupt (past every `except Exception`)."""


def resume_state(datamanager: Any) -> Dict[str, Any]:
    """What nerfstudio's checkpoint leaves out and an exact resume needs, as plain types (weights-only loadable):
    torch's (and CUDA's) random state - densification splits and DropGaussian draw from it -, Python's and numpy's
    global random state (eval image picks), and the datamanager's queue of unseen training / eval images with the
    generator that shuffles the next epoch (nerfstudio's FullImageDatamanager)."""
    np_state = np.random.get_state()
    state: Dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *map(float, np_state[2:])],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    for name in ("train_unseen_cameras", "eval_unseen_cameras"):
        if isinstance(getattr(datamanager, name, None), list):
            state[name] = [int(i) for i in getattr(datamanager, name)]
    if isinstance(getattr(datamanager, "random_generator", None), random.Random):
        state["camera_generator"] = datamanager.random_generator.getstate()
    return state


def restore_resume_state(datamanager: Any, state: Dict[str, Any]) -> None:
    """The inverse of resume_state, after everything of set-up that draws random numbers has run."""
    torch.set_rng_state(state["torch"])
    random.setstate(_tuples(state["python"]))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    for name in ("train_unseen_cameras", "eval_unseen_cameras"):
        if name in state and hasattr(datamanager, name):
            setattr(datamanager, name, list(state[name]))
    if "camera_generator" in state:
        if not isinstance(getattr(datamanager, "random_generator", None), random.Random):
            datamanager.random_generator = random.Random()
        datamanager.random_generator.setstate(_tuples(state["camera_generator"]))


def _on_cpu(value: Any) -> Any:
    """A copy of nested dicts / lists / tuples whose tensors are cloned into CPU memory."""
    if isinstance(value, torch.Tensor):
        return value.detach().to("cpu", copy=True)
    if isinstance(value, dict):
        return {k: _on_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_on_cpu(v) for v in value)
    return copy.deepcopy(value)


def _tuples(value: Any) -> Any:
    """random.getstate()'s nested tuples, which a checkpoint round trip may turn into lists."""
    return tuple(_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def close_event_writers() -> None:
    """Flush and close nerfstudio's tensorboard writers and forget every event writer and pending event (the
    module-globals of `nerfstudio.utils.writer`), so that no writer thread writes into the run folder after a failing
    start has put it back (or into a folder that is gone), and a later run in this process starts with none."""
    for event_writer in writer.EVENT_WRITERS:
        backend = getattr(event_writer, "tb_writer", None)
        if backend is not None:
            backend.close()
    writer.EVENT_WRITERS.clear()
    writer.EVENT_STORAGE.clear()


@dataclass
class DualDiff3DTrainerConfig(TrainerConfig):
    """nerfstudio's TrainerConfig building `DualDiff3DTrainer`; an existing run's config.yml is kept until set-up."""

    _target: Type = field(default_factory=lambda: DualDiff3DTrainer)
    """target class to instantiate"""

    def save_config(self, keep_existing: bool = True) -> None:
        """Save config.yml in the run folder. nerfstudio's `train.main` calls this before the data is read: then
        (`keep_existing`) nothing is written; `DualDiff3DTrainer.setup` writes it once set-up succeeded."""
        path = self.get_base_dir() / CONFIG_FILE
        if keep_existing:
            if path.is_file():
                CONSOLE.log(f"{path} exists (an earlier run): it is replaced only once this run's set-up succeeded")
            return
        super().save_config()


class DualDiff3DTrainer(Trainer):
    """nerfstudio's Trainer; errors of ours become one line (see the module docstring)."""

    config: DualDiff3DTrainerConfig

    def setup(self, test_mode: Literal["test", "val", "inference"] = "val") -> None:
        # The state the plain twin starts from (rro.final_guard_plain_twin); a resumed run reads it from its checkpoint.
        self._twin_fork: Optional[Dict[str, Any]] = None
        self._start_guard: Optional[RunFolderGuard] = None
        self._exiting = False  # set once a stop signal ended the run: stop signals stay ignored until the process exits
        # A stop signal in set-up is ours: nerfstudio's launch() would swallow Ctrl-C's KeyboardInterrupt (exit 0).
        if isinstance(self.config.pipeline.datamanager, RRODatamanagerConfig):  # a config.yml from before RROPipeline
            self.config.pipeline = RROPipelineConfig.of(self.config.pipeline)
        handlers = self._install_signal_handlers(self._on_start_signal)
        try:
            with one_line_errors():
                problem = cannot_write(self.base_dir, folder=True)
                if problem is not None:  # nerfstudio would fail with a traceback at the end of set-up
                    raise RunFolderError(f"--output-dir {self.config.output_dir}: {problem}")
                if comms.is_main_process():  # until the first iteration finished, a failing start is undone
                    self._start_guard = RunFolderGuard.take(self.base_dir)
                super().setup(test_mode=test_mode)
                # Fails in the first iteration otherwise, after nerfstudio wrote into the run folder.
                select_backend(self.pipeline.model.config.rasterizer_backend, torch.device(self.device).type)
            self._finish_setup()
        except KeyboardInterrupt as stop:
            kept = self._undo_start()
            name = stop.args[0] if isinstance(stop, _StartSignal) else "SIGINT"
            raise SystemExit(report_error(TrainingInterrupted(
                f"{name} during set-up: stopped before the first iteration; "
                + ("the run folder is as it was" if kept else "see the log for what could not be restored")))) from None
        except BaseException:
            self._undo_start()
            raise
        finally:
            if not self._exiting:
                self._restore_signal_handlers(handlers)

    def _install_signal_handlers(self, handler) -> Dict[int, Any]:
        """`handler` for SIGTERM and SIGINT (main thread only); returns the handlers it replaced."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        return {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}

    @staticmethod
    def _restore_signal_handlers(handlers: Dict[int, Any]) -> None:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)

    def _on_start_signal(self, signum, frame) -> None:
        self._ignore_stop_signals()
        raise _StartSignal(signal.Signals(signum).name)

    def _ignore_stop_signals(self) -> None:
        """The run is stopping on a signal: a further one (an impatient user's next Ctrl-C) must not break into the
        undo, the checkpoint, the error line or the interpreter's exit hooks (torch's, nerfstudio's) with a
        traceback. SIGINT and SIGTERM stay ignored until the process has exited; SIGKILL still ends it. (A program that
        trains in-process, e.g. dualdiff3d-make-triplets, and goes on after catching TrainingInterrupted puts its own
        handlers back.)"""
        self._install_signal_handlers(signal.SIG_IGN)
        self._exiting = True

    def _undo_start(self) -> bool:
        """A failing start: put the run folder back as it was (RunFolderGuard); False if a file could not be. Stop
        signals are ignored from here on (the caller's `finally` puts its handlers back): the run is stopping already,
        and a further signal must not cut the undo short."""
        self._install_signal_handlers(signal.SIG_IGN)
        guard, self._start_guard = self._start_guard, None
        if guard is None:
            return True
        close_event_writers()  # their threads would go on writing into files the undo removes
        undone = guard.restore()
        if undone:
            CONSOLE.log(f"failed start undone: {undone}")
        return not guard.lost

    def _commit_start(self, step: int) -> None:
        """Last AFTER_TRAIN_ITERATION callback: the first iteration finished, the run folder is this run's now."""
        self._start_guard = None

    def _finish_setup(self) -> None:
        """After nerfstudio's set-up: the split record, our callbacks, then config.yml."""
        self._record_initialisation()
        self.callbacks.insert(0, TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION],
                                                  self._stop_if_signalled))
        # Before the RRO callback of the same step: the state the plain twin starts from (rro.final_guard_plain_twin).
        self.callbacks.insert(1, TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], self._fork_plain_twin))
        self.callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self._commit_start))
        if comms.is_main_process() and isinstance(self.config, DualDiff3DTrainerConfig):
            self.config.save_config(keep_existing=False)

    def _record_initialisation(self) -> None:
        """What the model's initialisation read and found (init=triangulated) goes into the split record, so the run
        folder's sparse_split.json lists the images it read beside the split they belong to."""
        record = getattr(self.pipeline.model, "init_record", None)
        outputs = getattr(self.pipeline.datamanager, "train_dataparser_outputs", None)
        split = getattr(outputs, "sparse_split", None)
        if record is not None and isinstance(split, dict):
            split["initialisation"] = record

    def train(self) -> None:
        self._stop_signal = None
        handlers = self._install_signal_handlers(self._on_stop_signal)
        try:
            with one_line_errors():
                try:
                    super().train()
                except KeyboardInterrupt:  # a second Ctrl-C (nerfstudio's launch would exit 0 on it)
                    raise TrainingInterrupted(f"second SIGINT at step {self.step}: stopped at once; the last "
                                              f"checkpoint in {self.checkpoint_dir} (if any) is the run") from None
                if self._stop_signal is not None:  # stopped during the final guard: its result was saved
                    self._ignore_stop_signals()
                    raise TrainingInterrupted(f"{self._stop_signal} after the last step: saved "
                                              f"{self.checkpoint_dir / checkpoint_file_name(self.step)}")
        except BaseException:
            if self._start_guard is not None:  # the first iteration did not finish: undo the start
                self._undo_start()
            raise
        finally:
            if not self._exiting:
                self._restore_signal_handlers(handlers)

    def _on_stop_signal(self, signum, frame) -> None:
        if self._stop_signal is not None and signum == signal.SIGINT:
            self._ignore_stop_signals()
            raise KeyboardInterrupt  # a second Ctrl-C: stop now, as nerfstudio would
        self._stop_signal = signal.Signals(signum).name
        CONSOLE.print(f"[bold yellow]{self._stop_signal}: finishing this iteration, then saving a checkpoint")

    def _stop_if_signalled(self, step: int) -> None:
        """First BEFORE_TRAIN_ITERATION callback: after a stop signal, checkpoint the last finished iteration (all
        of its callbacks ran) and end the run before anything of `step` happens; after a skipped refinement round,
        checkpoint that round's iteration and go on."""
        loop = getattr(self.pipeline.datamanager, "rro_loop", None)
        if getattr(loop, "suspended", False):
            return  # the plain twin checks the signal itself and never writes a checkpoint
        if getattr(loop, "checkpoint_request", None) and step - 1 >= self._start_step:
            self.save_checkpoint(step - 1)
            CONSOLE.print(f"[bold yellow][RRO] {loop.checkpoint_request}: saved "
                          f"{self.checkpoint_dir / checkpoint_file_name(step - 1)}; training goes on")
            loop.checkpoint_request = None
        if getattr(self, "_stop_signal", None) is None:
            return
        last = step - 1
        self._ignore_stop_signals()  # the stop is decided: the checkpoint below is written whole
        if last < self._start_step:
            raise TrainingInterrupted(f"{self._stop_signal} before the first iteration: no checkpoint written")
        self.save_checkpoint(last)
        path = self.checkpoint_dir / checkpoint_file_name(last)
        raise TrainingInterrupted(
            f"{self._stop_signal} at step {step}: saved {path}; resume with the same command plus --load-dir "
            f"{self.checkpoint_dir} and --max-num-iterations set to the steps still to train"
        )

    def _load_checkpoint(self) -> None:
        # nerfstudio 1.1.5's Trainer._load_checkpoint with its asserts and raw torch errors turned into one line; the
        # loading itself (pipeline, optimizers, schedulers, grad scaler) is the same.
        config = self.config
        if config.load_dir is None and config.load_checkpoint is None:
            CONSOLE.print("No Nerfstudio checkpoint to load, so training from scratch.")
            return
        path = checkpoint_path(config.load_dir, config.load_step) if config.load_dir is not None else config.load_checkpoint
        state = read_checkpoint(path)
        try:
            self.pipeline.load_pipeline(state["pipeline"], state["step"])
            self.optimizers.load_optimizers(state["optimizers"])
            if "schedulers" in state and config.load_scheduler:
                self.optimizers.load_schedulers(state["schedulers"])
            self.grad_scaler.load_state_dict(state["scalers"])
        except (RuntimeError, KeyError, ValueError) as err:
            if isinstance(err, DualDiff3DError):
                raise
            raise CheckpointError(f"{path}: does not fit this method's model ({type(err).__name__}: "
                                  f"{first_line(err, 240)})") from err
        if RESUME_KEY in state:  # checkpoints of nerfstudio's own Trainer (or older ones of ours) lack it
            restore_resume_state(self.pipeline.datamanager, state[RESUME_KEY])
        self._twin_fork = state.get(TWIN_KEY)  # a run resumed in its RRO phase still trains its plain twin
        self._start_step = state["step"] + 1
        CONSOLE.print(f"Done loading Nerfstudio checkpoint from {path}")

    def save_checkpoint(self, step: int) -> None:
        # nerfstudio 1.1.5's Trainer.save_checkpoint (same file name and entries, same pruning of older ones) plus
        # RESUME_KEY, written to a temporary file first and renamed: a kill while saving leaves the last checkpoint.
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        path = self.checkpoint_dir / checkpoint_file_name(step)
        pipeline = self.pipeline.module if hasattr(self.pipeline, "module") else self.pipeline
        state = {
            "step": step,
            "pipeline": pipeline.state_dict(),
            "optimizers": {k: v.state_dict() for k, v in self.optimizers.optimizers.items()},
            "schedulers": {k: v.state_dict() for k, v in self.optimizers.schedulers.items()},
            "scalers": self.grad_scaler.state_dict(),
            RESUME_KEY: resume_state(pipeline.datamanager),
        }
        if self._twin_fork is not None:
            state[TWIN_KEY] = self._twin_fork
        partial = path.with_name(f".{path.name}.partial")
        torch.save(state, partial)
        os.replace(partial, path)
        if self.config.save_only_latest_checkpoint:
            for old in self.checkpoint_dir.glob("*.ckpt"):
                if old != path:
                    old.unlink()

    def _after_train(self) -> None:
        # nerfstudio 1.1.5's Trainer.train ends with _after_train, which saves the final checkpoint and then runs the
        # AFTER_TRAIN callbacks: the RRO final guard must run before that save, so it is called here.
        datamanager = self.pipeline.datamanager
        if isinstance(self.pipeline, RROPipeline) and isinstance(datamanager, RRODatamanager):
            self.pipeline.finish_training(self.step)
            self._plain_twin_guard(datamanager)
        super()._after_train()

    # ------------------------------------------------------------------ the plain twin (rro.final_guard_plain_twin)
    def _state(self) -> Dict[str, Any]:
        """Everything a checkpoint holds (pipeline, optimizers, schedulers, grad scaler, random state, image queues),
        copied in memory."""
        pipeline = self.pipeline.module if hasattr(self.pipeline, "module") else self.pipeline
        return _on_cpu({
            "pipeline": pipeline.state_dict(),
            "optimizers": {k: v.state_dict() for k, v in self.optimizers.optimizers.items()},
            "schedulers": {k: v.state_dict() for k, v in self.optimizers.schedulers.items()},
            "scalers": self.grad_scaler.state_dict(),
            RESUME_KEY: resume_state(pipeline.datamanager),
        })  # in CPU memory: the refiner needs the GPU's

    def _load_state(self, state: Dict[str, Any], step: int) -> None:
        """The inverse of _state (as _load_checkpoint loads a checkpoint, then the optimizers re-pointed)."""
        self.pipeline.load_pipeline(state["pipeline"], step)
        self.optimizers.load_optimizers(state["optimizers"])
        self.optimizers.load_schedulers(state["schedulers"])
        self.grad_scaler.load_state_dict(state["scalers"])
        rebind_optimizers(self.pipeline.model.gauss_params, self.optimizers)
        restore_resume_state(self.pipeline.datamanager, state[RESUME_KEY])

    def _fork_plain_twin(self, step: int) -> None:
        """Second BEFORE_TRAIN_ITERATION callback: at the RRO phase's first step, remember the state (in memory)."""
        loop = getattr(self.pipeline.datamanager, "rro_loop", None)
        if (loop is None or loop.suspended or not loop.config.final_guard_plain_twin or loop.schedule is None
                or not loop.schedule.num_rounds or step != loop.schedule.refine_start):
            return
        self._twin_fork = {"step": step, "state": self._state()}

    def _plain_twin_guard(self, datamanager: RRODatamanager) -> None:
        """Train the plain continuation from the RRO phase's start, validate it against the RRO result, keep the RRO
        result only if it passes RollbackGuard.prefers_plain_twin (score, PSNR margin, LPIPS bound); the loop's
        record, pool and decisions stay those of the RRO phase."""
        loop = datamanager.rro_loop
        fork, self._twin_fork = self._twin_fork, None  # the final checkpoint carries no fork
        if (loop is None or not loop.config.final_guard or not loop.config.final_guard_plain_twin
                or loop.accepted_views() == 0):
            return  # off, or nothing reached training: this run is already its plain twin
        if fork is None:
            CONSOLE.log("[yellow][RRO] plain twin skipped: no copy of the RRO phase's start (a checkpoint from before "
                        "this version, or the phase began before a resume from such a checkpoint)")
            return
        model, last, start = self.pipeline.model, self.step, fork["step"]
        rro_metrics = loop.validation_metrics(model)
        rro_state = self._state()
        rro_extra = rro_state["pipeline"].get("datamanager._extra_state")
        CONSOLE.print(f"[bold][RRO] plain twin: training steps {start}..{last} on the real views only, from the RRO "
                      "phase's start, to compare with the RRO result")
        t0 = time.perf_counter()
        self._load_state(fork["state"], start)
        loop.suspended = True
        error = None
        try:
            self.pipeline.train()
            for step in range(start, last + 1):
                if getattr(self, "_stop_signal", None) is not None:
                    break  # stopped: the RRO result is kept and saved as the last checkpoint
                for callback in self.callbacks:
                    callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
                self.train_iteration(step)
                for callback in self.callbacks:
                    callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        except Exception as err:  # noqa: BLE001 - e.g. out of memory: the RRO result is kept and saved
            error = f"{type(err).__name__}: {first_line(err, 200)}"
        finally:
            loop.suspended = False
        interrupted = getattr(self, "_stop_signal", None) is not None or error is not None
        twin_metrics = None if interrupted else loop.validation_metrics(model)
        keep_twin = twin_metrics is not None and loop.prefers_plain_twin(rro_metrics, twin_metrics)
        if keep_twin:
            if rro_extra is not None:
                datamanager.set_extra_state(rro_extra)  # the RRO phase's record and pool, the twin's scene
        else:
            self._load_state(rro_state, last)
        measured = lambda m, key: None if m is None or m[key] != m[key] else m[key]  # noqa: E731 - NaN: not measured
        twin = {f"{who}_{key}": measured(m, key) for who, m in (("twin", twin_metrics), ("rro", rro_metrics))
                for key in ("score", "psnr", "lpips")}
        twin.update({"rule": loop.twin_rule(), "kept": "plain twin" if keep_twin else "rro",
                     "seconds": round(time.perf_counter() - t0, 2), "interrupted": interrupted,
                     **({"error": error} if error else {})})
        loop.record_plain_twin(twin)
        style = "bold yellow" if keep_twin else "bold green"
        if interrupted:
            CONSOLE.print(f"[bold yellow][RRO] plain twin stopped ({error or 'stop signal'}): kept the RRO result")
        else:
            lpips = lambda m: "" if m["lpips"] != m["lpips"] else f" / LPIPS {m['lpips']:.4f}"  # noqa: E731
            CONSOLE.print(f"[{style}][RRO] plain twin validates at PSNR {twin_metrics['psnr']:.2f}"
                          f"{lpips(twin_metrics)}, "
                          f"the RRO result at {rro_metrics['psnr']:.2f}{lpips(rro_metrics)} -> kept "
                          f"{'the plain twin' if keep_twin else 'the RRO result'} ({loop.twin_rule()})")
