"""Bake and fit from the sidebar, in a worker process, with a progress bar and cancel."""

import bpy
from bpy.app.handlers import persistent

from ..addon import modes, pipeline, scene as pvrt_scene, worker
from .preferences import cluster_args

_job = {"job": None, "steps": [], "label": ""}


def _bake_args(props, path, editable: bool = False):
    return ["bake", path, "--directions", str(props.directions), "--samples",
            str(props.samples), "--heldout", str(props.heldout), "--resume"] + \
        (["--editable-colours"] if editable or props.editable_colours else []) + cluster_args()


def _what_to_fit(props) -> list[str]:
    """The panel's choice of what the fit fits: its byte budgets if set, else its modes."""
    budgets = props.byte_budgets.strip()
    return ["--bytes", budgets] if budgets else ["--modes", props.modes]


def _fit_args(props, path):
    return ["fit", path, "--no-save"] + _what_to_fit(props)


def _estimate_args(props, path):
    return ["estimate", path, "--directions", str(props.directions), "--samples",
            str(props.samples), "--heldout", str(props.heldout)] + _what_to_fit(props) + \
        (["--editable-colours"] if props.editable_colours else [])


def estimate_status(plan: dict) -> str:
    """One line for the panel from ``./pvrt estimate``'s plan."""
    if not plan:
        return "Estimate: the worker gave no plan"
    sec = plan["seconds"]
    candidates = len(plan.get("budget_candidates") or ())
    fits = f" ({candidates} candidates for the byte budgets)" if candidates else ""
    none = [f"{m['budget']:g}" for m in plan.get("modes", ()) if m.get("budget") and
            m["mode"] is None]
    fits += f", nothing fits {', '.join(none)} B" if none else ""
    return (f"Estimate: {plan['rays']['total']:,} rays, bake {sec['bake'] / 60:.1f} min, fit "
            f"{sec['fit'] / 60:.1f} min{fits}, peak {plan['peak_rss_gb']:.1f} GB, "
            f"{(plan['disk_gb']['bake_cache'] + plan['disk_gb']['fit']):.2f} GB on disk")


def fit_settings_error(props, bakes_first: bool) -> str | None:
    """Why the panel's fit settings would fail the fit step (checked before a bake that
    would run first), or None."""
    if bakes_first and props.heldout < 1:
        return "Fitting needs held-out directions: set Held-out Directions to 1 or more"
    try:
        if props.byte_budgets.strip():
            modes.parse_byte_budgets(props.byte_budgets.strip())
        else:
            modes.parse_modes(props.modes)
    except ValueError as exc:
        return str(exc)
    return None


def running() -> bool:
    return _job["job"] is not None


def stop_job() -> None:
    """Cancel the worker, if one runs, and forget the job (finished chunks stay cached)."""
    job = _job["job"]
    if job is not None:
        job.cancel()
    _job.update(job=None, steps=[], label="")


@persistent
def stop_job_on_load(*_args):
    """A worker bakes the file it was started for: opening or starting another stops it."""
    stop_job()


def _redraw(context):
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


class PVRT_OT_background_job(bpy.types.Operator):
    """Bake (and fit) the saved file in a background worker; Blender stays responsive"""

    bl_idname = "pvrt.background_job"
    bl_label = "Bake in Background"
    bl_options = {"REGISTER"}

    # SKIP_SAVE: every button sets what it means; a remembered value would leak into the next
    what: bpy.props.EnumProperty(items=[("BAKE_FIT", "Bake and Fit", ""),
                                        ("BAKE", "Bake", ""), ("FIT", "Fit", ""),
                                        ("ESTIMATE", "Estimate", "")],
                                 default="BAKE_FIT", options={"SKIP_SAVE"})
    editable_colours: bpy.props.BoolProperty(
        name="Editable Colours", default=False, options={"SKIP_SAVE"},
        description="Bake with editable colours whatever the panel's option says")
    _timer = None

    @classmethod
    def poll(cls, context):
        return not running() and pvrt_scene.find_object("surface", context.scene) is not None

    def execute(self, context):
        if not bpy.data.filepath:
            self.report({"ERROR"}, "Save the .blend first: the bake cache lives next to it")
            return {"CANCELLED"}
        if bpy.data.is_dirty:
            bpy.ops.wm.save_mainfile()
        props = context.scene.pvrt
        if "FIT" in self.what:
            problem = fit_settings_error(props, bakes_first="BAKE" in self.what)
            if problem:
                self.report({"ERROR"}, problem)
                return {"CANCELLED"}
        path = bpy.data.filepath
        steps = []
        if self.what == "ESTIMATE":
            steps.append(("estimate", _estimate_args(props, path)))
        if "BAKE" in self.what:
            steps.append(("bake", _bake_args(props, path, self.editable_colours)))
        if "FIT" in self.what:
            steps.append(("fit", _fit_args(props, path)))
        _job["steps"] = steps
        if not self._next_step(context):
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _next_step(self, context) -> bool:
        label, args = _job["steps"].pop(0)
        try:
            command = worker.worker_command(args, bpy.app.binary_path or None)
            _job["job"] = worker.BackgroundJob(command)
        except (OSError, RuntimeError) as exc:
            self.report({"ERROR"}, f"cannot start the worker: {exc}")
            _job["job"] = None
            return False
        _job["label"] = label
        return True

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        job = _job["job"]
        props = context.scene.pvrt
        if job is None:  # cancelled
            return self._finish(context, "Cancelled; finished chunks are kept", {"WARNING"})
        alive = job.poll()
        props.job_progress = job.fraction
        props.status = job.describe()
        _redraw(context)
        if alive:
            return {"PASS_THROUGH"}
        if job.error:
            return self._finish(context, f"{_job['label']}: {job.error}", {"ERROR"})
        try:
            self._step_done(context, job)
        except Exception as exc:            # the job must end, whatever went wrong here
            return self._finish(context, f"{_job['label']}: {exc}", {"ERROR"})
        if _job["steps"]:
            if self._next_step(context):
                return {"PASS_THROUGH"}
            return self._finish(context, "could not start the next step", {"ERROR"})
        return self._finish(context, props.status, {"INFO"})

    def _step_done(self, context, job) -> None:
        """What a finished step leaves: the fitted models attached, or its figures."""
        props = context.scene.pvrt
        if _job["label"] == "fit":
            surface = pvrt_scene.find_object("surface", context.scene)
            if surface is None:
                raise RuntimeError("the PVRT surface is no longer in the scene: nothing to "
                                   "attach the fitted models to")
            rows = pipeline.attach_fitted(surface, bpy.data.filepath)
            props.status = ", ".join(f"{r['spec']} {r['psnr']:.1f} dB" for r in rows)
            # a step of its own: Ctrl+Z undoes the attach, not the step before the job too
            if bpy.ops.ed.undo_push.poll():
                bpy.ops.ed.undo_push(message="PVRT: fitted modes attached")
        elif _job["label"] == "estimate":
            props.status = estimate_status((job.result or {}).get("estimate") or {})
        elif _job["label"] == "bake":
            r = job.result or {}
            props.status = (f"baked {r.get('rays', 0):,} rays in {r.get('seconds', 0):.0f} s "
                            f"({r.get('rays_per_s', 0):,.0f} rays/s)")

    def cancel(self, context):
        """Blender ends the modal operator (a file is opened or a new one started)."""
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        stop_job()

    def _finish(self, context, message, level):
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None
        _job.update(job=None, steps=[], label="")
        context.scene.pvrt.job_progress = 0.0
        context.scene.pvrt.status = message
        self.report(level, message)
        _redraw(context)
        return {"FINISHED"} if "ERROR" not in level else {"CANCELLED"}


class PVRT_OT_cancel_job(bpy.types.Operator):
    """Stop the background bake; finished chunks stay in the cache for --resume"""

    bl_idname = "pvrt.cancel_job"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return running()

    def execute(self, context):
        _job["steps"] = []
        job = _job["job"]
        if job is not None:
            job.cancel()
        _job["job"] = None          # the modal operator sees it at its next tick and ends
        return {"FINISHED"}


def draw_jobs(layout, context):
    props = context.scene.pvrt
    box = layout.box()
    box.label(text="2. Bake and Fit", icon="RENDER_STILL")
    col = box.column(align=True)
    col.prop(props, "directions")
    col.prop(props, "samples")
    col.prop(props, "heldout")
    box.prop(props, "editable_colours")
    if props.editable_colours:
        box.label(text=_editable_cost(context), icon="INFO")
    row = box.row()
    row.active = not props.byte_budgets.strip()          # budgets choose the modes instead
    row.prop(props, "modes")
    box.prop(props, "byte_budgets")
    if running():
        box.progress(factor=props.job_progress, type="BAR", text=props.status or "working")
        box.operator("pvrt.cancel_job", icon="CANCEL")
    else:
        row = box.row(align=True)
        row.operator("pvrt.background_job", text="Bake in Background",
                     icon="PLAY").what = "BAKE_FIT"
        row.operator("pvrt.background_job", text="Fit Only", icon="FILE_REFRESH").what = "FIT"
        box.operator("pvrt.background_job", text="Estimate the Cost",
                     icon="TIME").what = "ESTIMATE"
        if props.status:
            box.label(text=props.status)


def _editable_cost(context) -> str:
    """What an editable-colours bake costs for the scene's ramp, in renders per ray."""
    from ..addon import element_colours, live

    node = live.volume_ramp(context.scene)
    if node is None:
        return "Needs the PVRT volume's Transfer Function ramp"
    n = len(node.color_ramp.elements)
    passes = element_colours.n_passes(n)
    return (f"{n} colours: {passes} render{'s' if passes > 1 else ''} per ray "
            f"({passes}x a plain bake)")


def register_extra():
    if stop_job_on_load not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(stop_job_on_load)


def unregister_extra():
    for h in list(bpy.app.handlers.load_pre):
        if getattr(h, "__name__", "") == stop_job_on_load.__name__:
            bpy.app.handlers.load_pre.remove(h)
    stop_job()


CLASSES = (PVRT_OT_background_job, PVRT_OT_cancel_job)
