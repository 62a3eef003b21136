"""Run by tests/test_paraview.py as
``xvfb-run -a -s "-screen 0 1280x1024x24 -noreset" pvpython check_xdmf.py RUN.xdmf SHOT.png SCALE [RUN.pvd]``.

Opens the run with both of ParaView's XDMF readers, as a user would, and prints one JSON object:
per reader, per time step, what ParaView sees (array names and sizes, bounds, and how far Warp
By Vector moves the points out of the plane and away from point + scale * displacement); with
RUN.pvd (``hmpnm export``), the same through ParaView's PVD reader.  Then it
saves a screenshot of the saturation over the warped lattice.  The assertions are the test's.
"""
import json
import sys

import numpy as np
from paraview import servermanager as sm
from paraview.simple import (ColorBy, GetActiveViewOrCreate, PVDReader, Render, ResetCamera, SaveScreenshot,
                             Show, UpdatePipeline, WarpByVector, XDMFReader, Xdmf3ReaderS)
from vtk.util.numpy_support import vtk_to_numpy


def arrays(attributes):
    out = {}
    for k in range(attributes.GetNumberOfArrays()):
        arr = attributes.GetArray(k)
        out[attributes.GetArrayName(k)] = [arr.GetNumberOfTuples(), arr.GetNumberOfComponents()]
    return out


def inspect(reader, scale):
    warp = WarpByVector(Input=reader, Vectors=["POINTS", "displacement"], ScaleFactor=scale)
    steps = []
    for t in reader.TimestepValues:
        UpdatePipeline(time=t, proxy=warp)
        grid = sm.Fetch(reader)
        warped = sm.Fetch(warp)
        p0 = vtk_to_numpy(grid.GetPoints().GetData())
        p1 = vtk_to_numpy(warped.GetPoints().GetData())
        u = vtk_to_numpy(grid.GetPointData().GetArray("displacement"))
        steps.append({
            "time": t, "type": grid.GetClassName(),
            "points": grid.GetNumberOfPoints(), "cells": grid.GetNumberOfCells(),
            "cell_arrays": arrays(grid.GetCellData()), "point_arrays": arrays(grid.GetPointData()),
            "bounds": list(grid.GetBounds()), "warped_bounds": list(warped.GetBounds()),
            "warp_out_of_plane": float(np.abs(p1[:, 2]).max()),
            "warp_error": float(np.abs(p1 - (p0 + scale * u)).max()),
            "warp_moved": float(np.abs(p1 - p0).max()),
            "saturation_sum": float(vtk_to_numpy(grid.GetCellData().GetArray("saturation")).sum()),
            "pressure_sum": float(vtk_to_numpy(grid.GetCellData().GetArray("pressure")).sum()),
            "displacement_sum": float(np.abs(u).sum()),
        })
    return steps, warp


def main():
    xdmf, shot, scale = sys.argv[1], sys.argv[2], float(sys.argv[3])
    result = {}
    warp = None
    for name, make in (("XDMFReader", lambda: XDMFReader(FileNames=[xdmf])),
                       ("Xdmf3ReaderS", lambda: Xdmf3ReaderS(FileName=[xdmf]))):
        reader = make()
        result[name], warp = inspect(reader, scale)
    if len(sys.argv) > 4:
        result["PVDReader"] = inspect(PVDReader(FileName=sys.argv[4]), scale)[0]
    # Saturation over the warped lattice, at the last time, as a user would look at it.
    view = GetActiveViewOrCreate("RenderView")
    view.ViewSize = [600, 600]
    view.ViewTime = warp.Input.TimestepValues[-1]
    display = Show(warp, view)
    ColorBy(display, ("CELLS", "saturation"))
    display.RescaleTransferFunctionToDataRange(True)
    view.CameraPosition = [0, 0, 1]
    view.CameraViewUp = [0, 1, 0]
    ResetCamera(view)
    Render(view)
    SaveScreenshot(shot, view, ImageResolution=[600, 600])
    print("RESULT " + json.dumps(result), flush=True)


main()
