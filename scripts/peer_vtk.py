#!/usr/bin/env python3
"""VTK's side of `voxwarp bench peer`: renders the scene voxwarp exported with
vtkFixedPointVolumeRayCastMapper (ParaView's CPU volume path) and writes one PNG and the
mapper's time per view.

    python peer_vtk.py DIR    # reads DIR/scene.json and DIR/volume.raw, writes DIR/vtk.json

scene.json is written by `voxwarp bench peer` (app/src/cmd/bench_peer.rs, struct PeerScene:
keep the keys in sync).
"""
import json
import sys
import time

import vtk
from vtkmodules.util import numpy_support  # noqa: F401  (fails early when numpy is missing)

SCALARS = {"u8": vtk.VTK_UNSIGNED_CHAR, "u16": vtk.VTK_UNSIGNED_SHORT, "f32": vtk.VTK_FLOAT}


def main(out):
    with open(f"{out}/scene.json") as f:
        scene = json.load(f)
    dims = scene["dims"]
    reader = vtk.vtkImageReader2()
    reader.SetFileName(f"{out}/{scene['raw']}")
    reader.SetDataScalarType(SCALARS[scene["scalar"]])
    reader.SetDataByteOrderToLittleEndian()
    reader.SetNumberOfScalarComponents(1)
    reader.SetFileDimensionality(3)
    reader.SetDataExtent(0, dims[0] - 1, 0, dims[1] - 1, 0, dims[2] - 1)
    reader.SetDataSpacing(*scene["spacing"])
    reader.SetDataOrigin(*scene["origin"])
    # voxwarp's rows run top down in y as stored; VTK's reader would flip them otherwise.
    reader.FileLowerLeftOn()
    reader.Update()

    color = vtk.vtkColorTransferFunction()
    opacity = vtk.vtkPiecewiseFunction()
    for value, r, g, b, a in scene["tf"]:
        color.AddRGBPoint(value, r, g, b)
        opacity.AddPoint(value, a)
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(color)
    prop.SetScalarOpacity(opacity)
    # Opacity per sample: the TF's opacity holds per voxel step, as voxwarp's does.
    prop.SetScalarOpacityUnitDistance(scene["opacity_unit_distance"])
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOff()

    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputConnection(reader.GetOutputPort())
    mapper.SetNumberOfThreads(scene["threads"])
    mapper.AutoAdjustSampleDistancesOff()
    mapper.LockSampleDistanceToInputSpacingOff()
    mapper.SetSampleDistance(scene["sample_distance"])
    mapper.SetImageSampleDistance(1.0)

    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)
    renderer = vtk.vtkRenderer()
    renderer.SetBackground(0, 0, 0)
    renderer.AddVolume(volume)
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(scene["width"], scene["height"])
    window.AddRenderer(renderer)
    camera = renderer.GetActiveCamera()

    def look(view):
        camera.SetPosition(*view["position"])
        camera.SetFocalPoint(*view["focal_point"])
        camera.SetViewUp(*view["view_up"])
        camera.SetViewAngle(view["view_angle_deg"])
        renderer.ResetCameraClippingRange()

    # Warm-up: the first render builds the mapper's tables and its min/max volume.
    for view in scene["views"]:
        look(view)
        window.Render()
    views = []
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(window)
    grab.SetInputBufferTypeToRGBA()
    grab.ReadFrontBufferOff()
    writer = vtk.vtkPNGWriter()
    for i, view in enumerate(scene["views"]):
        look(view)
        start = time.perf_counter()
        window.Render()
        wall = (time.perf_counter() - start) * 1e3
        views.append({"mapper_ms": mapper.GetTimeToDraw() * 1e3, "wall_ms": wall})
        grab.Modified()
        grab.Update()
        writer.SetInputConnection(grab.GetOutputPort())
        writer.SetFileName(f"{out}/vtk_{i:03}.png")
        writer.Write()
    report = {
        "vtk_version": vtk.vtkVersion.GetVTKVersion(),
        "window": window.GetClassName(),
        "threads": mapper.GetNumberOfThreads(),
        "views": views,
    }
    with open(f"{out}/vtk.json", "w") as f:
        json.dump(report, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
