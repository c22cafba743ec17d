// Blink_C_wrapper.h: PCIe interface with a 3-argument Write_image and separate trigger setters
#define BLINK_C_WRAPPER_API __declspec(dllexport)
extern "C" {
  BLINK_C_WRAPPER_API void Create_SDK(unsigned int* n_boards_found, int *constructed_ok);
  BLINK_C_WRAPPER_API void Delete_SDK();
  BLINK_C_WRAPPER_API const char* Get_last_error_message();
  BLINK_C_WRAPPER_API int Write_image(int board, unsigned char* image, unsigned int trigger_timeout_ms);
  BLINK_C_WRAPPER_API int ImageWriteComplete(int board, unsigned int trigger_timeout_ms);
  BLINK_C_WRAPPER_API int Load_LUT_file(int board, char* LUT_file);
  BLINK_C_WRAPPER_API double Read_SLM_temperature(int board);
  BLINK_C_WRAPPER_API int Get_image_width(int board);
  BLINK_C_WRAPPER_API int Get_image_height(int board);
  BLINK_C_WRAPPER_API int Get_image_depth(int board);
  BLINK_C_WRAPPER_API int Read_Serial_Number(int board);
  BLINK_C_WRAPPER_API int SetWaitForTrigger(int board, bool waitForTrigger);
  BLINK_C_WRAPPER_API int SetFlipImmediate(int board, bool flipImmediate);
  BLINK_C_WRAPPER_API int SetOutputPulse(int board, bool outputPulse);
}
