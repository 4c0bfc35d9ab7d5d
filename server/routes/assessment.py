"""Assessment: the task, experts, proficiency rules, thresholds, trial verdicts, learning curves, the cohort."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Response

from sinusim.controller.assessment.protocol import TASK_PHASES
from sinusim.controller.assessment.proficiency import ProficiencyRules
from sinusim.server.assessment import cohort_csv
from sinusim.server.deps import AssessorDep, InstructorDep, RowId, RuntimeDep
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.schemas import (
    CohortPublic,
    CurvePublic,
    ExpertsPublic,
    ExpertUpdate,
    TaskPublic,
    ThresholdsPublic,
    TrialAssessmentPublic,
)

router = APIRouter(prefix="/api/assessment", tags=["assessment"], route_class=StrictJsonRoute)


@router.get("/task", response_model=TaskPublic)
def get_task(runtime: RuntimeDep) -> TaskPublic:
    """The task in force (change it with ``PUT /api/params/task``): settings, title, instructions, phases."""
    task = runtime.params.task
    return TaskPublic(params=task, title=task.title, instructions=task.instructions, phases=list(TASK_PHASES))


@router.get("/rules", response_model=ProficiencyRules)
def get_rules(assessor: AssessorDep) -> ProficiencyRules:
    return assessor.settings.proficiency_rules()


@router.put("/rules", response_model=ProficiencyRules)
def put_rules(body: ProficiencyRules, assessor: AssessorDep, _: InstructorDep) -> ProficiencyRules:
    """The rule's k (median + k MAD), the expert trials needed, K for proficiency, and hand-set thresholds."""
    return assessor.settings.set_proficiency_rules(body)


@router.get("/experts", response_model=ExpertsPublic)
def get_experts(assessor: AssessorDep) -> ExpertsPublic:
    return ExpertsPublic(items=assessor.experts())


@router.put("/experts/{subject_id}", response_model=ExpertsPublic)
def put_expert(subject_id: RowId, body: ExpertUpdate, assessor: AssessorDep, _: InstructorDep) -> ExpertsPublic:
    """Mark a subject as an expert (its complete trials set the thresholds) or not (404: no such subject)."""
    return ExpertsPublic(items=as_http(lambda: assessor.set_expert(subject_id, body.expert)))


@router.get("/thresholds", response_model=ThresholdsPublic)
def get_thresholds(assessor: AssessorDep) -> ThresholdsPublic:
    """Each metric's definition and threshold in force, with its source and rule."""
    return assessor.thresholds_public()


@router.get("/trials/{trial_id}", response_model=TrialAssessmentPublic)
def get_trial_assessment(trial_id: RowId, assessor: AssessorDep) -> TrialAssessmentPublic:
    """The trial judged against the thresholds in force (409 if it has no trainee metrics)."""
    return as_http(lambda: assessor.trial(trial_id))


@router.get("/subjects/{subject_id}/curve", response_model=CurvePublic)
def get_curve(subject_id: RowId, assessor: AssessorDep) -> CurvePublic:
    """A trainee's completed trials in order, judged, with the thresholds and the proficiency."""
    return as_http(lambda: assessor.curve(subject_id))


@router.get("/cohort", response_model=CohortPublic)
def get_cohort(assessor: AssessorDep, format: Literal["json", "csv"] = "json") -> CohortPublic | Response:  # noqa: A002
    """Subjects x metrics: last, best, trend, passes, proficient; ``?format=csv`` as an attachment."""
    cohort = assessor.cohort()
    if format == "csv":
        return Response(cohort_csv(cohort), media_type="text/csv",
                        headers={"Content-Disposition": 'attachment; filename="sinusim_cohort.csv"'})
    return cohort
