"""`forcewatch calibrate`: choose the score reference and threshold of a bundle on held-out data."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated

import typer

from forcewatch.commands._common import (
    CacheOption,
    ExecutorOption,
    FeedRateOption,
    JobsOption,
    RecipeOption,
    episode_progress,
    recipe_for,
    user_errors,
)


def calibrate(
    bundle: Annotated[Path, typer.Argument(help="Bundle folder written by `forcewatch export`.")],
    normal: Annotated[
        list[str],
        typer.Option(
            help="Files, folders or globs (absolute or relative; repeatable) of held-out "
            "episodes in any format the recipe reads; those without abnormal events set the "
            "false-alarm rate."
        ),
    ],
    events: Annotated[
        list[str] | None,
        typer.Option(
            help="Files, folders or globs of episodes with labelled abnormal events "
            "(repeatable); without them only false alarms are measured, no latency."
        ),
    ] = None,
    target_far: Annotated[
        float, typer.Option(help="Target false alarms per hour of normal work.")
    ] = 1.0,
    margin: Annotated[
        float, typer.Option(help="Relative margin on the conformal quantile.")
    ] = 0.25,
    reference_quantile: Annotated[
        float, typer.Option(help="Quantile of normal scores used as the score reference.")
    ] = 0.01,
    recipe: RecipeOption = None,
    rate_hz: FeedRateOption = None,
    cache: CacheOption = None,
    reports: Annotated[
        Path | None,
        typer.Option(
            help="Folder for the calibration plots (default: build/reports/calibration/<bundle "
            "folder name>)."
        ),
    ] = None,
    jobs: JobsOption = 0,
    executor: ExecutorOption = "local",
    reflex: Annotated[
        bool,
        typer.Option(
            help="Also calibrate a model-free force-rate reflex that the runtime ORs with the "
            "learned score (same false-alarm target)."
        ),
    ] = False,
    reflex_margin: Annotated[
        float, typer.Option(help="Relative margin on the reflex's conformal quantile.")
    ] = 0.25,
    reflex_cone: Annotated[
        bool,
        typer.Option(
            help="With --reflex: the reflex also fires on a lateral force that friction cannot "
            "explain, |F_xy| / F_z held 20 ms above the normals' level (needs force.x/y/z)."
        ),
    ] = False,
    reflex_cone_margin: Annotated[
        float, typer.Option(help="Relative margin on the friction cone's conformal quantile.")
    ] = 0.1,
    reflex_cone_motion: Annotated[
        bool,
        typer.Option(
            help="With --reflex-cone: the cone also fires on the lateral force off the tool's "
            "direction of motion (friction acts along it), over F_z, held 20 ms above the "
            "normals' level (needs lin_vel.x/y in the force's frame)."
        ),
    ] = False,
    reflex_cone_cop: Annotated[
        bool,
        typer.Option(
            help="With --reflex-cone: the cone also fires when the centre of pressure leaves "
            "the tool's patch, |m_xy| / F_z in m held 20 ms above the normals' level (needs "
            "torque.x/y at the tool point; the runtime takes them as aux)."
        ),
    ] = False,
    cap_factor: Annotated[
        float,
        typer.Option(
            help="Cap of the abnormal score A as a multiple of the threshold (> 1): how long "
            "the flag outlasts a disturbance."
        ),
    ] = 2.0,
    reset_on_clear: Annotated[
        bool,
        typer.Option(
            help="Restart the abnormal score A at 0 when the flag clears, so a flag that "
            "clears does not flicker on and off while A hovers at the threshold."
        ),
    ] = False,
    contact_loss: Annotated[
        bool,
        typer.Option(
            help="Also calibrate a model-free contact-loss rule (unloaded too long while it "
            "should press) that the runtime ORs with the learned score (same false-alarm "
            "target)."
        ),
    ] = False,
    contact_loss_margin: Annotated[
        float, typer.Option(help="Relative margin on the contact-loss rule's conformal quantile.")
    ] = 0.25,
    contact_loss_fraction: Annotated[
        float,
        typer.Option(
            help="Unloaded below this fraction of the commanded force (bundles fed a command)."
        ),
    ] = 0.3,
    contact_loss_arm_s: Annotated[
        float,
        typer.Option(help="Loaded time that arms the contact-loss rule \\[s]."),
    ] = 0.3,
    contact_loss_drop: Annotated[
        bool,
        typer.Option(
            help="Also fire the contact-loss rule on a fast unloading: the force lost within "
            "20 ms as a fraction of the command, calibrated the same way (needs --contact-loss)."
        ),
    ] = False,
    contact_loss_explained_drop: Annotated[
        bool,
        typer.Option(
            help="Let the drop trigger fire on explained samples too once they lose more than "
            "the normal episodes' explained samples ever do (a table falling away under a tool "
            "on a step's top), calibrated the same way (needs --contact-loss-drop and "
            "--contact-loss-gate)."
        ),
    ] = False,
    contact_loss_drop_margin: Annotated[
        float, typer.Option(help="Relative margin on the drop trigger's conformal quantile.")
    ] = 0.25,
    contact_loss_gate: Annotated[
        str | None,
        typer.Option(
            help="Gate the contact-loss rule on this channel, e.g. height_over_path (the tool's "
            "height above its reference path): unloading while the tool rides above its usual "
            "height (coming off a step or an obstacle) counts for neither trigger."
        ),
    ] = None,
    contact_loss_gate_m: Annotated[
        float,
        typer.Option(
            help="Height above the gate channel's usual value (its median over the normal "
            "episodes' loaded samples) that explains \\[m]."
        ),
    ] = 0.005,
    contact_loss_floor_s: Annotated[
        float,
        typer.Option(
            help="Follow a surface that has gone down: the gate's usual height is lowered by "
            "as much as the least loaded gate value of this trailing window is below its "
            "usual level (a dropped table, a table lower than the path); 0 turns it off \\[s]."
        ),
    ] = 2.0,
    allow_few_normal: Annotated[
        bool,
        typer.Option(
            help="Calibrate on fewer than 10 normal episodes anyway (the threshold is then "
            "their maximum and the false-alarm target is not guaranteed)."
        ),
    ] = False,
) -> None:
    """Write calibration.json into the bundle and plots; print latency, misses, false alarms."""
    with user_errors():
        from export.calibration.calibrate import CalibrationSettings
        from export.calibration.calibration_run import calibrate_bundle, resolve_episodes
        from export.errors import CalibrationError
        from export.runtime.contact_loss import ContactLossRule

        if reflex_cone and not reflex:
            raise CalibrationError("--reflex-cone needs --reflex (the friction cone is part of it)")
        if reflex_cone_motion and not reflex_cone:
            raise CalibrationError("--reflex-cone-motion needs --reflex-cone (it is part of it)")
        if reflex_cone_cop and not reflex_cone:
            raise CalibrationError("--reflex-cone-cop needs --reflex-cone (it is part of it)")
        if contact_loss_drop and not contact_loss:
            raise CalibrationError("--contact-loss-drop needs --contact-loss")
        if contact_loss_gate is not None and not contact_loss:
            raise CalibrationError("--contact-loss-gate needs --contact-loss")
        if contact_loss_explained_drop and not (contact_loss_drop and contact_loss_gate):
            raise CalibrationError(
                "--contact-loss-explained-drop needs --contact-loss-drop and --contact-loss-gate"
            )
        if not (math.isfinite(contact_loss_floor_s) and contact_loss_floor_s >= 0):
            raise CalibrationError(
                f"--contact-loss-floor-s must be 0 (off) or a positive number of seconds, "
                f"got {contact_loss_floor_s}"
            )
        for spec in [*normal, *(events or [])]:
            resolve_episodes(spec)  # a bad path fails before the recipe is looked for
        recipe = recipe_for(bundle, recipe)
        if reports is None:
            reports = Path("build/reports/calibration") / Path(bundle).resolve().name

        settings = CalibrationSettings(
            target_far_per_hour=target_far,
            margin=margin,
            reference_quantile=reference_quantile,
            reflex=reflex,
            reflex_margin=reflex_margin,
            reflex_cone=reflex_cone,
            reflex_cone_margin=reflex_cone_margin,
            reflex_cone_motion=reflex_cone_motion,
            reflex_cone_cop=reflex_cone_cop,
            cap_factor=cap_factor,
            reset_on_clear=reset_on_clear,
            contact_loss=ContactLossRule(
                unload_fraction=contact_loss_fraction,
                arm_s=contact_loss_arm_s,
                gate=contact_loss_gate,
                gate_m=contact_loss_gate_m,
                gate_floor_s=contact_loss_floor_s
                if contact_loss_gate is not None and contact_loss_floor_s > 0
                else None,
            )
            if contact_loss
            else None,
            contact_loss_margin=contact_loss_margin,
            contact_loss_drop=contact_loss_drop,
            contact_loss_drop_margin=contact_loss_drop_margin,
            contact_loss_explained_drop=contact_loss_explained_drop,
        )
        from pipeline.executor import executor_scope

        workers = jobs or os.cpu_count() or 1
        with executor_scope(executor, workers) as pool, episode_progress("calibrate") as done:
            cal, plots, warnings = calibrate_bundle(
                bundle,
                normal,
                events or None,
                recipe=recipe,
                settings=settings,
                reports_dir=reports,
                rate_hz=rate_hz,
                cache_dir=cache,
                jobs=workers,
                on_done=done,
                allow_few_normal=allow_few_normal,
                executor=pool,
            )
        for line in warnings:
            typer.echo(f"warning: {line}", err=True)
        fig, meth = cal.figures, cal.method
        lat = fig["detection_latency_ms"]
        typer.echo(
            f"score reference {cal.rule.score_reference:.2f} nat, threshold "
            f"{cal.threshold:.3f} nat*s (cap {cal.rule.cap:.3f}); "
            f"{meth['n_normal_episodes']} normal episodes, alpha per episode "
            f"{meth['alpha_episode_target']:.4f} "
            f"(guaranteed {meth['alpha_guaranteed']:.4f})"
        )
        far = fig["false_alarms_per_hour_normal"]
        typer.echo(
            f"false alarms: {fig['false_alarms_normal']} in {fig['normal_hours'] * 3600:.0f} "
            f"s of normal episodes ({far:.1f}/h), {fig['false_alarms_outside_events']} "
            f"outside events in event episodes"
        )
        med = "n/a" if lat["median"] is None else f"{lat['median']:.0f}"
        mx = "n/a" if lat["max"] is None else f"{lat['max']:.0f}"
        if fig["event_episodes"]:
            typer.echo(
                f"events: {fig['n_events']}, misses {fig['misses']}, detection latency "
                f"median {med} ms, max {mx} ms"
            )
        else:
            typer.echo("events: none given (--events), so no detection latency")
        for ev in fig["events"]:
            got = "missed" if ev["latency_ms"] is None else f"{ev['latency_ms']:.0f} ms"
            typer.echo(f"  {ev['episode']}: {ev['kind']} at {ev['onset_s']:.2f} s -> {got}")
        if cal.reflex is not None:
            typer.echo(
                f"reflex: force rate >= {cal.reflex.threshold:.0f} N/s for "
                f"{cal.reflex.persist_s * 1000:.0f} ms (OR'ed; figures above are the score's)"
            )
            if cal.reflex.cone_threshold is not None:
                rearm = cal.reflex.cone_rearm_s
                armed = "always armed" if rearm is None else f"rearmed {rearm:g} s after a flag"
                typer.echo(
                    f"reflex friction cone: |F_xy| / F_z >= {cal.reflex.cone_threshold:.2f} for "
                    f"{cal.reflex.cone_persist_s * 1000:.0f} ms (F_z > "
                    f"{cal.reflex.cone_min_force:g} N), {armed}"
                )
            if cal.reflex.cone_motion_threshold is not None:
                typer.echo(
                    f"  and lateral force off the motion / F_z >= "
                    f"{cal.reflex.cone_motion_threshold:.2f} (|F_xy| / F_z below "
                    f"{cal.reflex.cone_min_speed * 1000:g} mm/s)"
                )
            if cal.reflex.cone_cop_threshold is not None:
                typer.echo(
                    f"  and centre of pressure |m_xy| / F_z >= "
                    f"{cal.reflex.cone_cop_threshold * 1000:.1f} mm"
                )
        cl = cal.contact_loss
        if cl is not None:
            below = (
                f"F_z < {cl.unload_fraction:g} x {cl.command}"
                if cl.command
                else f"F_z < {cl.unload_n:g} N"
            )
            drop = (
                f", or when such a sample lost >= {cl.drop_threshold:.2f} x "
                f"max({cl.command or 0}, {cl.drop_floor_n:g} N) in "
                f"{cl.drop_window_s * 1000:.0f} ms"
                if math.isfinite(cl.drop_threshold)
                else ""
            )
            gate = (
                f", not while {cl.gate} is >= {cl.gate_m:g} above its usual {cl.gate_offset:.4g}"
                if cl.gate
                else ""
            )
            if cl.gate and math.isfinite(cl.explained_drop_threshold):
                gate += (
                    f" unless it lost >= {cl.explained_drop_threshold:.2f} x the command in "
                    f"{cl.drop_window_s * 1000:.0f} ms"
                )
            if cl.gate and cl.gate_floor_s is not None:
                gate += (
                    f" (lowered while its {cl.gate_floor_s:g} s loaded floor is below "
                    f"{cl.gate_floor:.4g})"
                )
            typer.echo(
                f"contact loss: {below} for >= {cl.threshold * 1000:.0f} ms{drop}{gate}, once "
                f"loaded {cl.arm_s * 1000:.0f} ms, held {cl.hold_s * 1000:.0f} ms (OR'ed)"
            )
        typer.echo(f"wrote {Path(bundle) / 'calibration.json'}")
        for p in plots:
            typer.echo(f"plot {p}")


def register(app: typer.Typer) -> None:
    """Add the `calibrate` verb."""
    app.command("calibrate")(calibrate)
